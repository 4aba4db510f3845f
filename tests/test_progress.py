"""What a fit prints while it works: a line per phase before the first step (stamped, with no
long silence), one timing line, "resuming from step N", the phases' seconds in history.json,
a plateau estimate that converges, chunk marks on cost.png and the batch's closing table."""

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from taichi_flow.fitting import progress
from taichi_flow.fitting.progress import Phases, PlateauEstimate, phase_seconds

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STAMP = re.compile(r"taichi-flow: \[\s*([0-9.]+) s\] (.*)")


def cli(*args, quiet=False, timeout=600):
    env = {**os.environ, "PYTHONPATH": ROOT}
    cmd = [sys.executable, "-m", "taichi_flow.app.cli", *(["-q"] if quiet else []), *map(str, args)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    r.wall = time.perf_counter() - t0
    return r


def stamped(stderr: str):
    """[(seconds, text)] of the stamped lines (tqdm's carriage returns split too)."""
    out = []
    for line in re.split(r"[\r\n]", stderr):
        m = STAMP.search(line)
        if m:
            out.append((float(m.group(1)), m.group(2)))
    return out


# ---- the plateau estimate, on cost curves whose stop is known --------------------------------
def simulate(curves, P, tol):
    """The fit loop's stopping rule (fit_loop.plateau, COARSE_TOL, COARSE_STEPS) run on one cost
    function per stage: the costs and, per step, (stage, stage_start)."""
    from taichi_flow.fitting.loop import COARSE_STEPS, COARSE_TOL, plateau

    costs, marks, stage, start = [], [], 0, 0
    last = len(curves) - 1
    while len(costs) < 100 * P:
        costs.append(curves[stage](len(costs) - start))
        marks.append((stage, start))
        n, coarse = len(costs) - start, stage < last
        if (
            n >= 2 * P
            and n % P == 0
            and (plateau(costs, P, tol * (COARSE_TOL if coarse else 1.0)) or (coarse and n >= COARSE_STEPS * P))
        ):
            if not coarse:
                break
            stage, start = stage + 1, len(costs)
    return costs, marks


def decay(a, b, tau, noise, seed):
    rng = np.random.default_rng(seed)
    return lambda s: a + b * np.exp(-s / tau) + noise * a * rng.standard_normal()


@pytest.mark.parametrize("noise,share", [(0.001, 1.0), (0.01, 0.9)])
def test_plateau_estimate_at_ten_percent(noise, share):
    """Decays of 0.2-1.5 test windows, 1-3 stages: the estimate at 10 % of the steps is within
    30 % of where the rule really stops (with 1 % noise per step, for at least 90 % of them)."""
    from taichi_flow.fitting.loop import COARSE_STEPS, COARSE_TOL

    P, tol = 100, 0.002
    ratios = []
    for seed in range(3):
        for tau in (20, 60, 150):
            for b in (0.05, 0.3, 1.0):
                for stages in (1, 2, 3):
                    curves = [decay(1.0, b, tau, noise, 1000 * seed + k) for k in range(stages)]
                    costs, marks = simulate(curves, P, tol)
                    k = int(0.1 * len(costs))
                    est = PlateauEstimate(P, tol, stages, COARSE_TOL, COARSE_STEPS, budget=10**6)
                    ratios.append(est.total(costs[:k], *marks[k - 1]) / len(costs))
    ratios = np.array(ratios)
    assert np.mean(np.abs(ratios - 1) <= 0.3) >= share, np.round(ratios, 2)


def test_plateau_estimate_converges_and_keeps_to_the_budget():
    from taichi_flow.fitting.loop import COARSE_STEPS, COARSE_TOL

    P, tol = 100, 0.002
    costs, marks = simulate([decay(1.0, 0.5, 300, 0.002, 7), decay(1.0, 0.5, 300, 0.002, 8)], P, tol)
    est = PlateauEstimate(P, tol, 2, COARSE_TOL, COARSE_STEPS, budget=10**6)
    N = len(costs)
    err = [abs(est.total(costs[:k], *marks[k - 1]) / N - 1) for k in (N // 2, int(0.8 * N), N - 1)]
    assert err[-1] <= 0.1 and err[1] <= 0.3, err  # close to the end it knows
    small = PlateauEstimate(P, tol, 2, COARSE_TOL, COARSE_STEPS, budget=150)
    assert small.total(costs[:50], 0, 0) == 150  # never past the budget
    assert est.total(costs[:N], *marks[N - 1]) >= N  # never below the steps made


# ---- phases --------------------------------------------------------------------------------
def test_phases_keep_seconds_in_order_and_sum_children(capsys):
    ph = Phases(enabled=True)
    with ph.phase("guide", "rigid guide: x"):
        time.sleep(0.05)
    ch = ph.child("chunk 1 of 2: ")
    ch.add("steps", 1.5, steps=10)
    ch.add("first_step", 2.0)
    ph.add("open_preprocess", 0.25)
    d = ph.as_dict()
    assert list(d) == ["open_preprocess", "guide", "first_step", "steps"]  # the order a fit goes through
    assert d["steps"] == {"count": 10, "seconds": 1.5} and d["guide"] >= 0.05
    assert ch.as_dict() == {"first_step": 2.0, "steps": {"count": 10, "seconds": 1.5}}
    assert abs(sum(phase_seconds(d).values()) - (0.25 + d["guide"] + 3.5)) < 1e-9
    err = capsys.readouterr().err
    assert re.search(r"taichi-flow: \[\s*[0-9.]+ s\] rigid guide: x", err)
    line = progress.format_phases(d)
    assert "10 steps 1.5 s" in line and "guides (first guesses of the motion)" in line


def test_heartbeat_names_a_long_phase(capsys, monkeypatch):
    monkeypatch.setattr(Phases, "HEARTBEAT", 0.6)
    ph = Phases(enabled=True)
    ph.say("warm start: slow")
    time.sleep(1.6)
    ph.quiet()
    time.sleep(1.0)  # quiet: no more beats
    lines = [s for s in stamped(capsys.readouterr().err)]
    beats = [t for t, m in lines if m.startswith("... warm start")]
    assert len(beats) >= 1 and all(t < 1.9 for t in beats), lines
    assert ph._beat is None  # its thread ended with the phase


def test_a_phase_block_ends_its_heartbeat(capsys, monkeypatch):
    """``with ph.phase(key, text)``: once the block ends, the heartbeat no longer names it (its
    thread ends: a leaked one would print into whatever runs next in the process), unless a line
    said inside the block started another phase, which goes on."""
    monkeypatch.setattr(Phases, "HEARTBEAT", 0.3)
    ph = Phases(enabled=True)
    with ph.phase("guide", "rigid guide: x"):
        time.sleep(0.5)
    end = ph.elapsed()
    assert ph._current is None
    time.sleep(1.2)
    lines = stamped(capsys.readouterr().err)
    assert all(t <= end + 0.05 for t, m in lines if m.startswith("... rigid guide")), lines
    assert ph._beat is None  # its thread ended with the phase
    with ph.phase("flow", "writing flow.npz"):
        ph.say("warm start: inside")
    assert ph._current == "warm start"  # the later line's phase is not ended by the block
    ph.quiet()


# ---- cost.png: chunk boundaries -------------------------------------------------------------
def test_cost_image_marks_chunk_starts():
    from taichi_flow.analysis.summary import CHUNK_MARK, chunk_starts, cost_image

    rng = np.random.default_rng(0)
    step = list(1 + rng.random(90))
    h = {
        "step_cost": step,
        "epoch_cost": [1.6, 1.5, 1.4],
        "epoch_steps": [30, 30, 30],
        "chunks": [{"steps": 30}, {"steps": 30}, {"steps": 30}],
    }
    assert chunk_starts(h) == [30, 60]
    img = cost_image(h)
    mark = np.all(img == np.array(CHUNK_MARK, np.uint8), axis=2)
    L, pw = 70, img.shape[1] - 70 - 16  # cost_image's margins
    cols = np.nonzero(mark[40:300].sum(0) > 20)[0]  # dashed vertical lines (labels excluded)
    for b in (30, 60):
        assert np.any(np.abs(cols - (L + b / 90 * pw)) <= 1), (b, cols)
    plain = {k: v for k, v in h.items() if k != "chunks"}
    assert not np.all(cost_image(plain) == np.array(CHUNK_MARK, np.uint8), axis=2).any()


# ---- the batch table ------------------------------------------------------------------------
def test_batch_table_lists_each_recording():
    from taichi_flow.app.batch import format_table

    doc = {
        "recordings": [
            {
                "name": "tabletop",
                "state": "done",
                "seconds": 61.234,
                "steps": 408,
                "stop_reason": "converged",
                "metrics": {"flow.epe": 0.00161, "flow.epe_dynamic": 0.00104},
            },
            {
                "name": "lidar-pair",
                "state": "done",
                "seconds": 120.0,
                "steps": 400,
                "stop_reason": "converged",
                "metrics": None,
            },
            {"name": "broken", "state": "failed", "seconds": None, "steps": None, "stop_reason": None, "metrics": None},
        ]
    }
    lines = format_table(json.loads(json.dumps(doc))).splitlines()
    assert lines[0].split() == ["recording", "state", "seconds", "steps", "stop", "score"]
    rows = {ln.split()[0]: ln for ln in lines[2:]}
    assert set(rows) == {"tabletop", "lidar-pair", "broken"}
    assert "61.2" in rows["tabletop"] and "408" in rows["tabletop"] and "dynamic EPE 1.04 mm" in rows["tabletop"]
    assert rows["lidar-pair"].rstrip().endswith("-") and "failed" in rows["broken"]


# ---- the command as a user runs it ------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("progress")
    rec = d / "rec"
    r = cli("synth", rec, "--frames", 6, "--width", 160, "--height", 120, quiet=True)
    assert r.returncode == 0, r.stderr
    return d, rec


@pytest.mark.slow
def test_fit_prints_its_phases_and_one_timing_line(tiny):
    d, rec = tiny
    run = d / "run"
    r = cli("fit", rec, "--out", run, "--arch", "cpu", "--max-steps", 20, "--no-rrd")
    assert r.returncode == 0, r.stderr
    lines = stamped(r.stderr)
    texts = [m for _, m in lines]
    order = [
        "reading and preprocessing",
        "motion estimate",
        "starting Taichi",
        "guide",
        "warm start",
        "fitting:",
        "compiling kernels",
        "s/step (",
    ]
    at = []
    for key in order:
        hits = [i for i, m in enumerate(texts) if key in m and not m.startswith("...")]
        assert hits, (key, texts)
        at.append(hits[0])
    assert at == sorted(at), texts
    times = [t for t, _ in lines]
    assert times == sorted(times)
    before_first = [t for t, m in lines[: at[-1]]] + [lines[at[-1]][0]]
    gaps = np.diff(before_first)
    # the heartbeat speaks after 5 s of silence; the first step's own line comes after 5 timed steps
    assert gaps[:-1].max() <= progress.Phases.HEARTBEAT + 1.0, list(zip(times, texts))
    assert len(re.findall(r"^fit: ", r.stdout, re.M)) == 1, r.stdout  # one timing line per fit
    assert re.search(r"^time: .* in all: ", r.stdout, re.M), r.stdout

    h = json.load(open(run / "history.json"))
    ph = h["phases"]
    for k in (
        "open_preprocess",
        "motion_estimate",
        "prepare",
        "guide",
        "warm_start",
        "first_step",
        "steps",
        "flow",
        "tracks",
        "metrics",
    ):
        assert k in ph, (k, ph)
    sec = phase_seconds(ph)
    assert all(v >= 0 for v in sec.values())
    assert sum(sec.values()) <= r.wall
    assert ph["steps"]["count"] == 19 and len(h["step_cost"]) == 20
    assert abs(sec["first_step"] + sec["steps"] - h["seconds"]) < 0.05  # the timing line's seconds
    assert h["estimates"][-1][0] == 20 and all(e[2] <= 20 for e in h["estimates"])  # within the budget


@pytest.mark.slow
def test_resume_says_from_which_step(tiny):
    d, rec = tiny
    run = d / "run-resume"
    r = cli("fit", rec, "--out", run, "--arch", "cpu", "--max-steps", 8, "--no-results", quiet=True)
    assert r.returncode == 0, r.stderr
    assert (run / "checkpoint.npz").exists()  # a budget stop leaves one
    r = cli("fit", rec, "--out", run, "--arch", "cpu", "--max-steps", 12, "--no-results", "--resume")
    assert r.returncode == 0, r.stderr
    assert any(m.startswith("resuming from step 8 ") for _, m in stamped(r.stderr)), r.stderr
    assert len(json.load(open(run / "history.json"))["step_cost"]) == 12


@pytest.mark.slow
def test_chunked_fit_says_chunk_i_of_n_and_sums_phases(tmp_path):
    rec, run = tmp_path / "rec8", tmp_path / "run"
    r = cli("synth", rec, "--frames", 8, "--width", 160, "--height", 120, quiet=True)
    assert r.returncode == 0, r.stderr
    r = cli("fit", rec, "--out", run, "--arch", "cpu", "--max-steps", 6, "--chunk", 5, "--overlap", 2, "--no-rrd")
    assert r.returncode == 0, r.stderr
    texts = [m for _, m in stamped(r.stderr)]
    assert any(m.startswith("2 chunks of up to 5 frames") for m in texts), texts
    first = [next(i for i, m in enumerate(texts) if m.startswith(f"chunk {c} of 2: frames")) for c in (1, 2)]
    assert first[0] < first[1]
    assert any(m.startswith("chunk 2 of 2: compiling kernels") for m in texts), texts
    assert "all 2 chunks" in r.stderr  # the bar over all chunks
    h = json.load(open(run / "history.json"))
    chunk_steps = [json.load(open(run / f"chunk_00{c}" / "history.json"))["phases"]["steps"]["count"] for c in (0, 1)]
    assert h["phases"]["steps"]["count"] == sum(chunk_steps) == 2 * 5
    assert "open_preprocess" in h["phases"] and "flow" in h["phases"]
    assert len(re.findall(r"^fit: ", r.stdout, re.M)) == 1, r.stdout


@pytest.mark.slow
def test_batch_ends_with_a_table_of_its_recordings(tiny, tmp_path):
    d, rec = tiny
    other = tmp_path / "second"
    r = cli("synth", other, "--frames", 4, "--width", 160, "--height", 120, "--seed", 3, quiet=True)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "batch"
    r = cli("batch", rec, other, "--out", out, "--arch", "cpu", "--max-steps", 5, "--no-rrd", quiet=True)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.split()[:2] == ["recording", "state"])
    rows = {ln.split()[0]: ln.split() for ln in lines[head + 2 : head + 4]}
    m = json.load(open(out / "batch.json"))
    assert set(rows) == {e["name"] for e in m["recordings"]} and len(rows) == 2
    for e in m["recordings"]:
        row = rows[e["name"]]
        assert row[1] == "done" and row[2] == f"{e['seconds']:.1f}" and row[3] == "5" and row[4] == "max_steps"


def test_bar_total_keeps_within_the_time_budget():
    from taichi_flow.fitting.loop import _Progress

    bar = _Progress(False, 1000, max_seconds=10.0, seconds_before=1.0)
    # 20 steps in 5 s, the first (compiling) one 1 s: 4 s / 19 steps; 10 - 1 - 5 = 4 s left
    total = bar.reestimate([1.0] * 20, 0, 0, 5.0, 1.0, 20)
    assert total == 20 + int(4.0 / (4.0 / 19))
    assert bar.estimates[-1][2] == total and abs(bar.estimates[-1][3] - 9.0) < 0.3  # the budget's end
    assert _Progress(False, 1000).reestimate([1.0] * 20, 0, 0, 5.0, 1.0, 20) == 1000  # no budget: the steps'


def test_a_fit_that_fails_stops_its_heartbeat(capsys, monkeypatch):
    """A fit that raises mid-phase leaves no heartbeat naming that phase (it would print for as
    long as the process lives: a notebook, a batch worker, a test session)."""
    from capture.sequence import Sequence
    from taichi_flow.fitting import loop

    monkeypatch.setattr(Phases, "HEARTBEAT", 0.3)

    def broken(*a, **k):
        raise RuntimeError("a failure while the field is built")

    monkeypatch.setattr(loop, "_build_field", broken)
    rng = np.random.default_rng(0)
    pts = [(rng.uniform(-1, 1, (400, 3)) + [0, 0, 2]).astype(np.float32) for _ in range(2)]
    seq = Sequence(points=pts, times=np.array([0.0, 0.1]))
    ph = Phases(enabled=True)
    with pytest.raises(RuntimeError, match="while the field is built"):
        loop.fit(seq, loop.FitConfig(max_steps=1, arch="cpu"), phases=ph)
    assert ph._current is None  # the phase the failure interrupted has ended
    capsys.readouterr()
    time.sleep(1.2)
    # (only this fit's phase: a heartbeat of some other fit in this process is not this test's)
    assert "... starting Taichi" not in capsys.readouterr().err
    assert ph._beat is None  # its thread ended
