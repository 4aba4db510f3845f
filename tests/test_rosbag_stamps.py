"""Bags whose header stamps repeat or are zero: pairing by stamp keeps one frame per stamp, and
says so (a note naming the topic, the counts and the stamps), or refuses with one line when that
leaves fewer than 2 frames; never a silent drop."""

import copy

import numpy as np
import pytest

import capture
from taichi_flow.app.cli import main

from rosbag_helpers import synthetic_source, write_bag


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return synthetic_source(tmp_path_factory)  # 4 frames, stamps T0 + i/15 s


def with_stamps(src, stamps):
    s = copy.copy(src)
    s.stamps = np.asarray(stamps, np.int64)
    return s


def frames_match(rec, src, frames):
    assert len(rec) == len(frames)
    for k, i in enumerate(frames):
        np.testing.assert_array_equal(rec[k].depth, src.depth_m[i])
        np.testing.assert_array_equal(rec[k].color, src.rgb[i])


def test_repeated_stamp_drops_one_frame_and_says_so(tmp_path, src, capsys):
    st = src.stamps.copy()
    st[2] = st[1]  # frame 2 re-sent with frame 1's stamp (depth, and colour 3 ms later)
    path = write_bag(tmp_path / "dup.bag", with_stamps(src, st), "ros1")
    with capture.open(path) as rec:
        frames_match(rec, src, [0, 1, 3])  # the first received of the two keeps the stamp
        np.testing.assert_array_equal(rec.stamps_ns, st[[0, 1, 3]])
        depth_note = [n for n in rec.notes if n.startswith("topic /camera/depth/image_raw")]
        colour_note = [n for n in rec.notes if n.startswith("topic /camera/color/image_raw")]
        assert len(depth_note) == 1 and len(colour_note) == 1, rec.notes
        assert "1 of 4 depth message(s) dropped" in depth_note[0]
        assert f"{st[1] / 1e9:.6f} s x2" in depth_note[0]
        assert "1 of 4 colour message(s) dropped" in colour_note[0]
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "3 frames paired" in out and "note: topic /camera/depth/image_raw: 1 of 4 depth message(s) dropped" in out


def test_all_zero_stamps_refused_naming_the_stamps(tmp_path, src, capsys):
    path = write_bag(tmp_path / "zero.bag", with_stamps(src, np.zeros(4)), "ros1")
    with pytest.raises(
        capture.LayoutError,
        match=r"zero\.bag: topic /camera/depth/image_raw: 3 of 4 depth "
        r"message\(s\) dropped: every header\.stamp is 0 .*leaves 1 frame\(s\)",
    ):
        capture.open(path)
    assert main(["-q", "fit", str(path), "--out", str(tmp_path / "run"), "--arch", "cpu"]) == 2
    out = capsys.readouterr().err
    err = [ln for ln in out.splitlines() if ln.startswith("taichi-flow: error:")]
    assert len(err) == 1 and "every header.stamp is 0" in err[0] and "zero.bag" in err[0], out
    assert "Traceback" not in out
    assert not (tmp_path / "run").exists()


def test_one_unstamped_frame_among_stamped_ones(tmp_path, src):
    st = src.stamps.copy()
    st[0] = 0  # frame 0 (depth) unstamped; its colour is stamped 3 ms after 0 and pairs nothing
    path = write_bag(tmp_path / "one0", with_stamps(src, st), "sqlite3")
    with capture.open(path) as rec:
        frames_match(rec, src, [1, 2, 3])
        np.testing.assert_allclose(rec.times, (src.stamps[1:] - src.stamps[1]) / 1e9)
        note = next(n for n in rec.notes if n.startswith("topic /camera/depth/image_raw"))
        assert "1 of 4 depth message(s) dropped: 1 with header.stamp 0 (unstamped)" in note


def test_repeated_colour_stamps_that_leave_one_pair_are_refused(tmp_path, src):
    """Depth stamped properly; a second colour topic whose messages all carry the first frame's
    stamp pairs one depth frame only."""
    from rosbag_helpers import image, typestore

    ts = typestore(False)

    def colour_same_stamp(w, add, write):
        add("/camera/color2/image_raw", "sensor_msgs/msg/Image")
        for i in range(len(src.stamps)):
            write(
                "/camera/color2/image_raw",
                int(src.stamps[i]) + 9_000_000,
                image(ts, False, int(src.stamps[0]), i, src.rgb[i], "rgb8"),
            )

    path = write_bag(tmp_path / "col2.bag", src, "ros1", extra=colour_same_stamp)
    with capture.open(path) as rec:  # the control: the ordinary colour topic pairs all four
        frames_match(rec, src, [0, 1, 2, 3])
        assert not any("dropped" in n for n in rec.notes), rec.notes
    with pytest.raises(
        capture.LayoutError,
        match=r"col2\.bag: topic /camera/color2/image_raw: 3 of 4 colour "
        r"message\(s\) dropped: 3 repeating .*x4.*leaves 1 frame",
    ):
        capture.open(path, color_topic="/camera/color2/image_raw")
