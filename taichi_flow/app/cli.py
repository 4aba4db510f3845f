"""``taichi-flow``: demo | synth | fit | flow | track | eval | view.

Errors a user can fix (a bad path, a bad file, a bad argument) are printed as one line naming
the problem, with exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import numpy as np

from taichi_flow.app.jobs import check_writable as _check_writable, early_cap as _early_cap  # noqa: F401
from taichi_flow.errors import BadInput, UserError, user_errors  # noqa: F401 - cli.UserError, as before


def _user_errors():
    """Exception types that mean bad input rather than a bug (``taichi_flow.errors.user_errors``)."""
    return user_errors()


# ---- commands ----------------------------------------------------------------------------


def cmd_synth(a):
    from capture import synthetic

    if os.path.isdir(a.out) and os.listdir(a.out) and not a.overwrite:
        raise UserError(f"{a.out}: exists and is not empty; pass --overwrite to replace it, or choose another folder")
    t0 = time.perf_counter()
    objects = tuple(a.objects.split(",")) if a.objects else None
    sensor_options = {}
    for kv in a.sensor_option:
        k, eq, v = kv.partition("=")
        try:
            sensor_options[k.strip()] = json.loads(v)
        except ValueError:
            eq = ""
        if not eq:
            raise UserError(f"--sensor-option {kv!r}: expected KEY=VALUE with a number or a JSON list as VALUE")
    path = synthetic.render(
        a.out,
        frames=a.frames,
        fps=a.fps,
        width=a.width,
        height=a.height,
        seed=a.seed,
        noise=a.noise,
        objects=objects,
        overwrite=a.overwrite,
        progress=not a.quiet,
        scene=a.scene,
        sensor=a.sensor,
        holes=a.holes,
        sensor_options=sensor_options or None,
        color=False if a.no_color else None,
    )
    meta = json.load(open(os.path.join(path, "meta.json")))["synthetic"]
    parts = ("color/, " if meta.get("color", True) else "") + "depth/, camera_intrinsic.json, meta.json, gt/"
    print(
        f"wrote a {meta['frames']}-frame {meta['width']}x{meta['height']} synthetic {a.scene} recording to {path} "
        f"({time.perf_counter() - t0:.1f} s): {parts}"
    )


def _fit_config(a):
    """The FitConfig of the fit options on namespace ``a`` (taichi_flow.app.options: an option the
    namespace lacks keeps FitConfig's default); an option the fit's field does not use is refused."""
    from taichi_flow.engine import device

    device.require(a.arch)  # --arch cuda without a GPU: one line and exit 2, before any work
    from taichi_flow.app import options
    from taichi_flow.engine.objective import ObjectiveConfig
    from taichi_flow.fitting.loop import FitConfig, _check_field_options

    try:
        values, objective = options.config_values(a)
    except ValueError as e:  # a --field-option that is not KEY=VALUE
        raise UserError(str(e)) from None
    try:
        obj = ObjectiveConfig(**objective)
    except ValueError as e:  # its messages start with the option's name: window, rollout, cluster_weight
        name, _, rest = str(e).partition(" ")
        raise UserError(f"--{name.replace('_', '-')} {rest}") from None
    cfg = FitConfig(**values, objective=obj)
    field = options.resolved_field(cfg.preset, cfg.field)  # None: known once the data is read
    if field is not None:
        refusal = options.unused_option(values, field, given=cfg.field)
        if refusal:
            raise UserError(refusal)
        if cfg.field == "auto":  # the --field-option keys of the field the preset will choose, before any work
            _check_field_options(field, cfg.field_options)
    return cfg


def _checked_fit_config(a):
    """``_fit_config(a)``: FitConfig and ObjectiveConfig check the option values with ValueError,
    whose messages name the option; raised as the user's BadInput."""
    try:
        return _fit_config(a)
    except ValueError as e:
        if isinstance(e, user_errors()):
            raise
        raise BadInput(str(e)) from None


def cmd_fit(a, callback=None):
    """Returns the FitResult (``batch`` workers read steps and stop reason from it); ``callback``
    is the fit loop's per-step callback."""
    return _fit_job(a, _checked_fit_config(a)).run(callback)


def _fit_job(a, cfg):
    """The ``jobs.FitJob`` of ``taichi-flow fit`` (or of every ``batch`` recording: without an
    input) with the options ``a`` and their FitConfig ``cfg``."""
    from taichi_flow.app.jobs import FitJob, ReadOptions
    from taichi_flow.viz.recording import rerun_missing

    if not a.no_rrd and (why := rerun_missing()):  # before the fit, not after it
        raise UserError(f"{getattr(a, 'input', None) or 'fit'}: cannot write recording.rrd: {why}; or pass --no-rrd")
    read = ReadOptions(
        voxel=a.voxel,
        depth_range=None if a.depth_range is None else tuple(a.depth_range),
        remove_plane=a.remove_plane,
        workspace=_workspace(a),
        remove_outliers=a.remove_outliers,
        open_options=_bag_options(a),
        **_camera_options(a),
    )
    return FitJob(
        input=getattr(a, "input", None),
        config=cfg,
        out=getattr(a, "out", None),
        read=read,
        chunk=getattr(a, "chunk", None),
        overlap=getattr(a, "overlap", None),
        resume=getattr(a, "resume", False),
        gt=getattr(a, "gt", None),
        results=not a.no_results,
        rrd=not a.no_rrd,
        full_res=a.full_res,
        quiet=a.quiet,
    )


def _open_run_and_recording(path, given=None, *, need=False, option="--recording"):
    """(Run, Recording or None). The recording is the one the run was fitted to (``given``, the
    command's --recording, or the absolute path kept in config.json), checked against its digest
    (``Run.find_recording``): another or an edited one is refused; a missing one is an error
    when the command ``need``s it (images, labels), else None."""
    from taichi_flow.runs.run import load_run
    import capture

    run = load_run(path)
    rp = run.find_recording(given, option=option, required=need)
    rec = None
    if rp:
        try:
            rec = capture.open(rp, **(run.sequence.meta.get("open_options") or {}))
        except Exception:  # noqa: BLE001 - an older run folder's source that no longer reads
            if need:
                raise
            rec = None
    return run, rec


def cmd_flow(a):
    from taichi_flow.app import pipeline

    if os.path.isdir(a.run):  # (a missing run folder is load_run's error)
        _check_writable(a.run)
    if a.full_res:  # the flow images need the depth images
        run, rec = _open_run_and_recording(a.run, getattr(a, "recording", None), need=True)
    else:
        from taichi_flow.runs.run import load_run

        run, rec = load_run(a.run), None
    print("wrote " + pipeline.write_flow_file(run, rec, full_res=a.full_res))


def cmd_track(a):
    from taichi_flow.app import pipeline
    from taichi_flow.analysis import tracks as TR

    if a.out is not None and os.path.isdir(a.out):
        raise UserError(f"--out {a.out}: is a folder; give the tracks .npz file to write")
    if a.grid is not None and a.grid < 1:
        raise UserError(f"--grid must be a pixel step >= 1, got {a.grid}")
    if a.out or os.path.isdir(a.run):
        _check_writable((os.path.dirname(a.out) or ".") if a.out else a.run, "--out" if a.out else "")
    if a.ply:
        _check_writable(a.ply, "--ply")
    run, rec = _open_run_and_recording(a.run, getattr(a, "recording", None), need=bool(a.pixels or a.mask or a.grid))
    F = a.from_frame
    if not 0 <= F < run.num_frames:
        raise UserError(f"--from-frame {F} is outside the run's frames 0..{run.num_frames - 1}")
    label = None
    needs_depth = a.pixels or a.mask or a.grid
    if needs_depth and (rec is None or rec.intrinsics is None):
        raise UserError("--pixels/--mask/--grid need the run's RGB-D recording (not found); give --points")
    fr = run.sequence.recording_frames  # sequence frame -> recording frame
    if a.points:
        pts = _load_array(a.points, (None, 3))
    elif a.pixels:
        px = _load_array(a.pixels, (None, 2)).astype(np.int64)
        pts, _ = TR.points_from_pixels(rec[fr[F]].depth, rec.intrinsics.K, px)
    elif a.mask:
        import cv2

        m = cv2.imread(a.mask, cv2.IMREAD_UNCHANGED)
        if m is None:
            raise UserError(f"{a.mask}: not a readable image")
        if m.ndim == 3:
            m = m[..., 0]
        pts, _ = TR.points_from_mask(rec[fr[F]].depth, rec.intrinsics.K, m > 0, max_points=a.max_tracks, seed=a.seed)
    elif a.grid:
        pts, _ = TR.grid_points(rec[fr[F]].depth, rec.intrinsics.K, step=a.grid)
    else:
        pts, qf, label = pipeline.default_track_queries(run, rec, max_tracks=a.max_tracks, seed=a.seed)
        F = None
    qf = np.full(len(pts), F) if F is not None else qf
    out = a.out or _tracks_out(run, a.overwrite)
    path = pipeline.write_tracks_file(
        run, pts, qf, label=label, recording=rec, substeps=a.substeps, out=out, ply_dir=a.ply
    )
    print(
        f"wrote {len(pts)} tracks over {run.num_frames} frames to {path}"
        + (f" and .ply frames to {a.ply}" if a.ply else "")
    )


def _tracks_out(run, overwrite: bool) -> str:
    """Where `track` writes without --out: RUN/tracks.npz when the run has none (or --overwrite),
    else beside it, RUN/tracks-2.npz, -3, ... (the fit's tracks, which `view` and `eval` read, stay)."""
    path = run.file("tracks.npz")
    if overwrite or not os.path.exists(path):
        return path
    k = 2
    while os.path.exists(os.path.join(run.path, f"tracks-{k}.npz")):
        k += 1
    print(f"taichi-flow: {path} is kept (--overwrite replaces it)", file=sys.stderr)
    return os.path.join(run.path, f"tracks-{k}.npz")


def _load_array(path, shape):
    try:
        x = np.load(path)
    except Exception as e:  # noqa: BLE001
        raise UserError(f"{path}: not a readable .npy array ({e})") from None
    if x.ndim != 2 or x.shape[1] != shape[1] or len(x) == 0:
        raise UserError(f"{path}: expected an (N, {shape[1]}) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise UserError(f"{path}: contains NaN or infinite values")
    return x


def cmd_eval(a):
    from taichi_flow.app import pipeline
    from taichi_flow.scoring.metrics import format_table

    if os.path.isdir(a.run):  # (a missing run folder is load_run's error)
        _check_writable(a.run)
    from taichi_flow.runs.run import load_run

    run = load_run(a.run)
    from taichi_flow.scoring import bench_formats as B

    fmt = a.format or (B.detect_format(a.gt, none_ok=True) if a.gt is not None and os.path.exists(a.gt) else None)
    if fmt == "tapvid3d" or fmt == "deepdeform" and a.gt is not None:  # a benchmark's files, where they lie
        if a.gt is None:
            raise UserError(f"--format {fmt} needs --gt PATH (the benchmark's file or sequence folder)")
        _write_eval(run, B.evaluate_benchmark(run, a.gt, fmt, substeps=a.substeps))
        return
    info = run.recording_info
    if a.gt is not None and info is not None and not info.get("has_gt", True):
        # the run's input has no ground truth of its own (a bag made from a recording): --gt names
        # where it is; its frames are paired by index and checked for their spacing (evaluate)
        if not os.path.exists(a.gt):
            raise UserError(f"--gt {a.gt}: no such file or folder")
        gt = a.gt
    else:  # the recording the run was fitted to, checked against its digest
        gt = run.find_recording(a.gt, option="--gt", required=True)
    if not a.static_scene and (fmt is None or a.format is not None):
        try:
            found = B.detect_format(gt, none_ok=True)  # None: evaluate_run says what is missing
        except B.BenchmarkFileError:  # more than one format: --format chose
            if a.format is None:
                raise
            found = a.format
        if a.format is not None and found is not None and found != a.format:
            raise UserError(f"--gt {gt}: holds {found} ground truth, not --format {a.format}")
        if found == "deepdeform":  # the run's own recording is a DeepDeform sequence folder
            _write_eval(run, B.evaluate_benchmark(run, gt, found, substeps=a.substeps))
            return
    m = pipeline.write_metrics_file(run, gt, static_scene=a.static_scene)
    print(format_table(m))
    print("wrote " + run.file("metrics.json"))


def _write_eval(run, m):
    from taichi_flow.scoring.metrics import format_table, write_metrics
    from taichi_flow.store.folder import naming

    with naming(run.file("metrics.json")):
        write_metrics(run.file("metrics.json"), m)
    print(format_table(m))
    print("wrote " + run.file("metrics.json"))


def cmd_view(a):
    from taichi_flow.viz import viewer as V
    from taichi_flow.viz.recording import rerun_missing

    if why := rerun_missing():
        raise UserError(f"{a.run}: cannot view: {why}")
    path = a.run if a.run.endswith(".rrd") else os.path.join(a.run, "recording.rrd")
    if a.dense or a.lossless:
        if a.run.endswith(".rrd"):
            raise UserError(
                f"{a.run}: --dense and --lossless rewrite a run folder's recording.rrd; pass the run folder"
            )
        from taichi_flow.app import pipeline

        # the camera images and the dense cloud come from the recording: the fit's own, checked
        run, rec = _open_run_and_recording(a.run, getattr(a, "recording", None), need=True)
        print("wrote " + pipeline.write_rrd(run, rec, dense=a.dense, lossless=a.lossless))
    if not os.path.exists(path):
        raise UserError(f"{path}: no such recording (run `taichi-flow fit` without --no-rrd first)")
    try:
        V.verify_rrd(path)  # a truncated or foreign file: one line and exit 2, never a silent empty output
    except V.RecordingUnreadable as e:
        raise UserError(str(e)) from None
    if a.screenshot:
        try:
            info = V.save_screenshot(path, a.screenshot, frame=a.frame, size=a.window_size)
        except V.ViewerUnavailable as e:
            raise UserError(
                f"{path}: cannot take a screenshot: {e} (without a GPU, install Mesa's software "
                "Vulkan driver: apt-get install mesa-vulkan-drivers)"
            ) from None
        for name, reports in info["views"]:
            for r in reports:
                print(f"taichi-flow: warning: view {name!r} reports: {r}", file=sys.stderr)
        print(f"wrote {a.screenshot} (frame {info['frame']})")
        return
    if a.serve:
        try:
            V.serve(
                path,
                bind=a.bind,
                web_port=a.web_port,
                grpc_port=a.grpc_port,
                say=lambda m: print(m, file=sys.stderr, flush=True),
            )
        except V.ViewerUnavailable as e:
            raise UserError(str(e)) from None
        return
    if a.connect or a.url or a.save or a.stdout:
        # Rerun's standard sinks: forward the recording's contents there (checked: V.forward)
        V.forward(
            path, connect=a.connect, url=a.url, save=a.save, stdout=a.stdout, overwrite=getattr(a, "overwrite", False)
        )
        if a.save:
            print(f"wrote {a.save}")
        return
    if a.headless:
        print(path)
        return
    try:
        V.open_native(path)
    except RuntimeError as e:
        raise UserError(str(e)) from None
    print(f"opened {path} in the Rerun viewer")


def cmd_demo(a):
    from taichi_flow.engine import device

    device.require(a.arch)  # --arch cuda without a GPU: one line and exit 2, before any work
    from taichi_flow.app.demo import run_demo

    run_demo(
        out=a.out,
        seconds=a.seconds,
        arch=a.arch,
        frames=a.frames,
        quiet=a.quiet,
        overwrite=a.overwrite,
        max_steps=a.max_steps,
    )


def cmd_info(a):
    """Describe a recording: for a ROS bag / MCAP its topics and what would be read from it."""
    import capture
    from capture import opening

    if _is_run_folder(a.input):
        print(_describe_run(a.input))
        return
    opts = _bag_options(a)
    if opening.detect(a.input) == "rosbag":
        from capture.readers.rosbag import describe

        print(describe(a.input, **opts))
        return
    with capture.open(a.input, **{k: v for k, v in {**opts, **_camera_options(a)}.items() if v is not None}) as rec:
        # one table: what was found beside the frames, given as an option, taken from the data, or assumed
        print(f"{rec.path}: {rec.kind} recording")
        print(opening.format_table(opening.recording_table(rec)))


def _is_run_folder(path: str) -> bool:
    return (
        os.path.isdir(path)
        and os.path.isfile(os.path.join(path, "config.json"))
        and (os.path.isfile(os.path.join(path, "field.npz")) or os.path.isfile(os.path.join(path, "chunks.json")))
    )


def _describe_run(path: str) -> str:
    """`info RUN`: what a run folder holds, from its JSON files alone (no Taichi, no field)."""
    from taichi_flow.store.folder import RunFolder

    folder = RunFolder(path)
    cfg = folder.read_config()
    hist = folder.read_history() or {}
    fitc = cfg.get("fit") or {}
    ver = (cfg.get("versions") or {}).get("taichi_flow")
    pts = cfg.get("num_points") or []
    lines = [
        f"{path}: taichi-flow run" + (f" (taichi-flow {ver})" if ver else ""),
        f"  source: {cfg.get('source') or 'unknown'}",
        f"  frames: {cfg.get('num_frames', '?')}"
        + (f", {min(pts)}" + (f"-{max(pts)}" if max(pts) > min(pts) else "") + " points per frame" if pts else ""),
        f"  fit: preset {fitc.get('preset', '?')}, field {fitc.get('field', '?')}, guide {fitc.get('guide', '?')}, "
        f"stop rule {fitc.get('stop', '?')}, seed {cfg.get('seed', '?')}, on {cfg.get('arch', '?')}",
    ]
    steps = len(hist.get("step_cost") or [])
    if hist:
        sps = hist.get("seconds_per_step")
        lines.append(
            f"  steps: {steps}"
            + (f", {sps:.3f} s/step" if isinstance(sps, (int, float)) else "")
            + f"; stopped by {hist.get('stop_reason', 'unknown')}"
        )
    elif os.path.exists(folder.file("checkpoint.npz")):
        lines.append("  steps: unfinished (a checkpoint to --resume from; no history.json yet)")
    have = [
        n
        for n in ("flow.npz", "tracks.npz", "metrics.json", "recording.rrd", "cost.png", "checkpoint.npz")
        if os.path.exists(os.path.join(path, n))
    ]
    lines.append("  files: " + (", ".join(have) if have else "(no results yet: `taichi-flow flow RUN`, `track RUN`)"))
    m = None
    mp = os.path.join(path, "metrics.json")
    if os.path.exists(mp):
        try:
            with open(mp) as f:
                m = json.load(f)
        except (OSError, ValueError) as e:
            lines.append(f"  scores: {mp} is unreadable ({e})")
    if m:
        fl, tr = m.get("flow") or {}, m.get("tracks") or {}
        mm = lambda v: f"{v * 1000:.2f} mm" if isinstance(v, (int, float)) else "n/a"
        sc = [
            f"{name} {mm(fl[k])}"
            for k, name in (("epe", "EPE"), ("epe_dynamic", "dynamic EPE"), ("epe_static", "static EPE"))
            if k in fl
        ]
        if "track_median_error" in tr:
            sc.append(f"track median error {mm(tr['track_median_error'])}")
        lines.append("  scores: " + (", ".join(sc) if sc else "(none)"))
    return "\n".join(lines)


def cmd_record(a):
    from capture.record import record

    path = record(a.out, a.seconds, width=a.width, height=a.height, fps=a.fps, serial=a.serial, overwrite=a.overwrite)
    print(
        f"wrote {path} ({a.seconds:g} s of {a.width}x{a.height} colour + depth at {a.fps} fps); "
        f"fit it with: taichi-flow fit {path} --out RUN"
    )


def _bag_options(a) -> dict:
    """The capture.open options of ROS bags / MCAP given on the command line (None = not given)."""
    return {k: getattr(a, k, None) for k in ("depth_topic", "color_topic", "info_topic", "start", "end", "every")}


def _camera_options(a) -> dict:
    """--intrinsics and --depth-scale as capture.open's intrinsics= and depth_scale= (None = not given)."""
    return {"intrinsics": getattr(a, "intrinsics", None), "depth_scale": getattr(a, "depth_scale", None)}


def _add_camera_options(s):
    g = s.add_argument_group("camera (RGB-D recordings)")
    g.add_argument(
        "--intrinsics",
        default=None,
        metavar="K",
        help="the camera intrinsics: an Open3D JSON, a 3x3 or 4x4 matrix as text (K top-left), a ROS "
        "camera_info.yaml, or fx,fy,cx,cy in pixels (default: the file beside the frames: "
        "camera_intrinsic.json, intrinsics.txt, K.txt, camera_info.yaml)",
    )
    g.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        metavar="UNITS",
        help="depth image units per metre (default: the recording's; 1000 = millimetres, TUM 5000)",
    )


def _workspace(a):
    w = getattr(a, "workspace", None)
    return None if w is None else (tuple(w[:3]), tuple(w[3:]))


def _add_bag_options(s):
    g = s.add_argument_group("ROS bags and MCAP (see `taichi-flow info BAG` for the topics)")
    g.add_argument(
        "--depth-topic",
        default=None,
        metavar="TOPIC",
        help="depth topic (default: a 16UC1/mono16/32FC1 or compressedDepth topic named *depth*, "
        "aligned_depth_to_color / depth_registered first)",
    )
    g.add_argument(
        "--color-topic",
        default=None,
        metavar="TOPIC",
        help="colour topic (default: one registered to the depth; none = grey points)",
    )
    g.add_argument(
        "--info-topic",
        default=None,
        metavar="TOPIC",
        help="sensor_msgs/CameraInfo topic (default: the depth's, by namespace and image size)",
    )
    g.add_argument(
        "--start",
        type=float,
        default=None,
        metavar="S",
        help="first second kept, from the first depth frame's header stamp",
    )
    g.add_argument(
        "--end",
        type=float,
        default=None,
        metavar="S",
        help="last second kept, from the first depth frame's header stamp",
    )
    g.add_argument("--every", type=int, default=None, metavar="N", help="keep every N-th frame")


def _add_fit_input_options(s):
    s.add_argument(
        "--workspace",
        type=float,
        nargs=6,
        default=None,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="keep only points inside this box, camera coordinates in metres (x right, y down, z forward)",
    )
    s.add_argument(
        "--remove-outliers",
        action="store_true",
        help="statistical outlier removal per frame (Open3D, 20 neighbours, 2 standard deviations)",
    )
    _add_camera_options(s)
    _add_bag_options(s)


def _add_info_and_record(sub):
    s = sub.add_parser(
        "info",
        help="describe a recording (for a ROS bag / MCAP: topics, counts, rates, choice)",
        description="Prints what capture.open reads from INPUT. For a ROS 1 .bag, a ROS 2 bag "
        "folder, an .mcap or .db3: every topic with its type, message count, rate and image "
        "encoding, and the depth, colour and CameraInfo topics that would be read (with the "
        "options given). Writes nothing.",
    )
    s.add_argument(
        "input",
        help="a recording (folder, .bag, .mcap, .db3, .mkv) or a run folder (its source, "
        "frames, steps, stop reason and scores)",
    )
    _add_camera_options(s)
    _add_bag_options(s)
    s.set_defaults(func=cmd_info)

    s = sub.add_parser(
        "record",
        help="record a connected RealSense camera to a .bag",
        description="Records colour and depth (aligned to colour) from a connected RealSense "
        "camera into OUT (a .bag, written under a temporary name and renamed at the end). "
        "Needs a RealSense camera on USB 3; exits with code 2 when none is connected.",
    )
    s.add_argument("out", help="the .bag file to write (must not exist unless --overwrite)")
    s.add_argument("--seconds", type=float, default=10.0, help="how long to record (default 10)")
    s.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    s.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    s.add_argument("--fps", type=int, default=30, help="frames per second (default 30)")
    s.add_argument("--serial", default=None, help="the camera's serial number when several are connected")
    s.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    s.set_defaults(func=cmd_record)


def _add_quiet_after(sub):
    """-q also after the subcommand (SUPPRESS: an absent -q leaves the top-level value alone)."""
    for sp in sub.choices.values():
        try:
            sp.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")
        except argparse.ArgumentError:  # the subcommand has its own -q
            pass


def _fit_option_names():
    """The namespace keys of the options `fit` and `batch` share."""
    p = argparse.ArgumentParser(add_help=False)
    _add_fit_options(p)
    return [x.dest for x in p._actions]


def cmd_batch(a):
    """Fit many recordings (taichi_flow.app.batch); returns 1 when some failed, listing them."""
    from taichi_flow.app import batch as B

    from dataclasses import replace

    job = _fit_job(a, _checked_fit_config(a))  # bad fit options are refused here, before any worker starts
    opts = {k: getattr(a, k) for k in _fit_option_names()}
    if a.workers < 1:
        raise UserError(f"--workers must be >= 1, got {a.workers}")
    m = B.run_batch(
        a.inputs,
        a.out,
        opts,
        job=replace(job, out=None),  # each recording's: jobs.for_recording
        engine=a.engine,
        workers=a.workers,
        threads=a.threads,
        retry_failed=a.retry_failed,
        ray_address=a.ray_address,
        num_cpus=a.num_cpus,
        ray_max_retries=a.ray_max_retries,
        progress=not a.quiet,
    )
    c = m.counts()
    print(B.format_table(m))  # name, state, seconds, steps, stop, score: from batch.json
    print(
        f"batch: {len(m.entries)} recordings in {m.path}: {c['done']} done, {c['failed']} failed"
        + (f", {c['pending'] + c['running']} not run" if c["pending"] + c["running"] else "")
    )
    failed = [e for e in m.entries if e["state"] == "failed"]
    for e in failed:
        print(
            f"failed: {e['name']} ({e['input']}): {e['error']} [log: {os.path.join(m.dir, 'logs', e['name'] + '.log')}]"
        )
    return 1 if failed or c["pending"] + c["running"] else 0


def cmd_export(a):
    """Write runs' flow (and tracks) in a layout for training or other tools (taichi_flow.runs.export)."""
    from taichi_flow.runs import export as X

    if getattr(a, "recording", None) is not None and len(a.runs) != 1:
        raise UserError(f"--recording names one run's recording; export the {len(a.runs)} runs one at a time")
    if a.format == "tapvid3d" and a.no_tracks:
        raise UserError("--format tapvid3d exports the tracks; it cannot go with --no-tracks")
    for src, out in X.export_runs(
        a.runs,
        a.out,
        fmt=a.format,
        tracks=not a.no_tracks,
        overwrite=a.overwrite,
        recording=getattr(a, "recording", None),
        min_confidence=getattr(a, "min_confidence", None),
    ):
        print(f"exported {src} -> {out}")


DEMO_HELP = {"max_steps": "also stop the fit after this many steps"}  # demo's own help of the fit's options

RECORDING_HELP = (
    "the recording the run was fitted to, when it has moved (default: the absolute path config.json "
    "keeps; it is checked against the digest kept there)"
)

VIEW_HELP = """Shows RUN/recording.rrd (the default layout: the fitted points, flow and tracks in 3-D,
the colour and depth images, per-frame plots, the training cost and a description).

  on this machine:   taichi-flow view RUN                 (spawns the native Rerun viewer)
  elsewhere:         copy RUN/recording.rrd and run `rerun recording.rrd` (pip install rerun-sdk)
  in a browser:      taichi-flow view RUN --serve         (http://127.0.0.1:9090; from another machine
                     forward the ports, `ssh -L 9090:localhost:9090 -L 9876:localhost:9876 HOST`,
                     or listen on every interface with --bind 0.0.0.0)
  a screenshot:      taichi-flow view RUN --screenshot OUT.png [--frame N]   (headless; without a
                     GPU it needs Mesa's software Vulkan: apt-get install mesa-vulkan-drivers)

Rerun's own flags also work: --connect/--url (a running viewer), --save FILE.rrd, --stdout."""


# ---- parser --------------------------------------------------------------------------------


def _add_fit_options(s):
    """The options of `fit` that `batch` shares (everything but INPUT, --out, --resume, --gt,
    --checkpoint-every): FitConfig's (taichi_flow.app.options), then reading the input and writing
    the results."""
    from taichi_flow.app import options

    options.add_options(s, options.FIT)
    s.add_argument(
        "--voxel",
        type=float,
        default=None,
        help="voxel down-sampling size in metres for RGB-D input (default: none; 0 = off)",
    )
    s.add_argument("--remove-plane", action="store_true", help="remove the table plane (RANSAC)")
    s.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=None,
        help="metres of depth kept for RGB-D input (default: 0.1 m to the 99.5th percentile of the "
        "recording's depth widened 10 %%, at most 10 m; printed)",
    )
    s.add_argument("--full-res", action="store_true", help="also write flow images at every valid pixel")
    s.add_argument("--no-rrd", action="store_true", help="do not write recording.rrd")
    s.add_argument("--no-results", action="store_true", help="only fit (no flow/tracks/metrics/rrd)")
    s.add_argument(
        "--chunk",
        type=int,
        default=None,
        metavar="N",
        help="long recordings: fit in overlapping chunks of N frames (>= 3), each warm-started from "
        "the last; memory follows N, not the recording's length",
    )
    s.add_argument(
        "--overlap",
        type=int,
        default=None,
        metavar="K",
        help="frames shared by consecutive chunks (2 <= K < N; default 2 x (--window - 1), 8 at window "
        "5: every frame a chunk owns then has a window's frames of the chunk on both sides, a smaller "
        "K fits the frames near the chunks' ends with less motion); each chunk owns half. --resume "
        "continues a stopped chunked fit: finished chunks are kept",
    )
    _add_fit_input_options(s)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="taichi-flow",
        description=("Scene flow and long-horizon 3D point tracks for depth recordings: EulerFlow fitted in Taichi."),
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    from taichi_flow._version import __version__

    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    from taichi_flow.app import options

    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=options.DeferredParser)

    s = sub.add_parser(
        "demo",
        help="render a synthetic tabletop recording, fit it, score it, write a .rrd",
        description="Renders a synthetic tabletop recording (OUT-recording/, runs/demo-recording/ by "
        "default), fits the "
        "EulerFlow field on the best available arch within a time budget, and writes flow.npz, "
        "tracks.npz, metrics.json and recording.rrd into the run folder.",
    )
    s.add_argument("--out", default="runs/demo", help="run folder (default runs/demo)")
    s.add_argument("--seconds", type=float, default=150.0, help="fit budget in seconds (default 150)")
    s.add_argument("--frames", type=int, default=10, help="frames to render (default 10)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing demo run folder")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser(
        "synth",
        help="render a synthetic RGB-D recording (tabletop, garment, body, room) with exact ground truth",
        description="Writes OUT/color/*.png (not for the depth-only body scene), OUT/depth/*.png "
        "(uint16 mm), camera_intrinsic.json, meta.json, timestamps.txt and gt/ (flow, labels, tracks, "
        "objects.json; with --sensor kinect also sensor_*.npy, what the sensor model did per pixel).",
    )
    s.add_argument("out", help="output folder (must not exist or be empty)")
    s.add_argument(
        "--scene",
        default="tabletop",
        choices=("tabletop", "garment", "body", "room"),
        help="tabletop (default); garment: a shirt lifted ~25 cm by two hands (mean motion 23 cm), 1.1-1.6 m away, "
        "textured colour; body: a walking capsule body 2.3-3.9 m away, ~13 cm/frame, depth only; room: a still "
        "room with furniture, legs and thin poles 1.5-3.4 m away, filmed by a hand-held camera (the flow is the "
        "camera's motion, ~1 cm/frame)",
    )
    s.add_argument(
        "--sensor",
        default=None,
        choices=("legacy", "kinect"),
        help="depth sensor model: legacy (the tabletop's default) or kinect (depth-dependent correlated "
        "noise, flying pixels, projector shadows, dropout; the garment and body scenes' default)",
    )
    s.add_argument(
        "--sensor-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a kinect sensor model field, e.g. disparity_step=0.125 or axial_mm=1.5 (repeatable)",
    )
    s.add_argument("--holes", type=float, default=0.0, help="fraction of each frame lost in random discs (default 0)")
    s.add_argument(
        "--no-color",
        action="store_true",
        help="depth only: write no color/ (a depth-only sensor's recording; the plain fit then has no colour "
        "flow to use), whatever the scene",
    )
    s.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames to render (default: the scene's: tabletop 30, garment 2, body 5)",
    )
    s.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frames per second; motions are in m/s (default: the scene's: tabletop 15, garment 1, body 10)",
    )
    s.add_argument("--width", type=int, default=None, help="image width in pixels (default: 640; body 600)")
    s.add_argument("--height", type=int, default=None, help="image height in pixels (default: 480; body 500)")
    s.add_argument(
        "--seed", type=int, default=0, help="seed of the depth noise, missing pixels and track queries (default 0)"
    )
    s.add_argument(
        "--noise",
        type=float,
        default=1.0,
        help="depth-noise scale, a factor on the sensor model's noise (default 1.0; 0 = noiseless)",
    )
    s.add_argument(
        "--objects", default=None, help="comma-separated movers (default: the scene's; tabletop box,ball,cloth,rod)"
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing non-empty OUT")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser(
        "fit",
        help="fit the EulerFlow field to a recording",
        description="Reads INPUT (an Open3D or TUM RGB-D folder, a ROS 1 .bag, a ROS 2 bag folder, "
        "an .mcap or .db3 file, a RealSense .bag, an Azure Kinect "
        ".mkv, a folder of .ply/.pcd/.npy/.npz point-cloud frames, an Argoverse 2 log, or a "
        "sequence .npz) and writes the run folder RUN: config.json, field.npz, sequence.npz, "
        "history.json, checkpoint.npz, flow.npz, tracks.npz, metrics.json (when the input has "
        "ground truth) and recording.rrd.",
    )
    s.add_argument("input", help="the recording (any layout capture.open reads) or a sequence .npz")
    s.add_argument("--out", required=True, help="run folder to write (must not exist unless --resume)")
    s.add_argument(
        "--resume",
        action="store_true",
        help="continue a killed fit from RUN/checkpoint.npz (without one: the same fit again from step 0)",
    )
    s.add_argument("--gt", default=None, help="recording with ground truth to score against (default: the input)")
    s.set_defaults(func=cmd_fit)

    s = sub.add_parser(
        "batch",
        help="fit many recordings, on this machine or a Ray cluster",
        description="Fits every INPUT (recording paths, glob patterns, or .txt/.list files of paths) "
        "as `taichi-flow fit` would, one run folder per recording under OUT (named after the "
        "recording), and keeps OUT/batch.json (per recording: state pending/running/done/failed, "
        "error, seconds, metrics). Rerunning skips done recordings and resumes killed ones from "
        "their checkpoints. Exit code 0: all done; 1: some failed (listed); 2: bad arguments.",
    )
    s.add_argument("inputs", nargs="+", metavar="INPUT", help="recordings, glob patterns or lists of paths")
    s.add_argument("--out", required=True, help="batch folder: OUT/batch.json, OUT/NAME/ run folders, OUT/logs/")
    s.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: worker processes on this machine (default); ray: one Ray task per recording",
    )
    s.add_argument("--workers", type=int, default=1, help="local engine: fits at a time (default 1)")
    s.add_argument(
        "--threads",
        type=int,
        default=None,
        help="Taichi CPU threads per worker (local: also the cores each worker is pinned to; default: "
        "cores / workers, or --num-cpus with Ray). Taichi compiles its kernels once per thread count",
    )
    s.add_argument("--retry-failed", action="store_true", help="also rerun (and resume) recordings that failed")
    s.add_argument(
        "--ray-address",
        default=None,
        help="ray engine: the cluster (default, as ray.init(): RAY_ADDRESS, else a cluster running on this "
        "machine, else start a local one); auto (a running cluster, else an error), local (start one "
        "here), HOST:PORT or ray://HOST:PORT; one that does not answer within 15 s is an error",
    )
    s.add_argument("--num-cpus", type=float, default=1, help="ray engine: CPUs per task (default 1)")
    s.add_argument(
        "--ray-max-retries",
        type=int,
        default=2,
        help="ray engine: reruns of a task whose worker died; each resumes from its checkpoint (default 2)",
    )
    s.set_defaults(func=cmd_batch)

    s = sub.add_parser(
        "export",
        help="write runs' flow and tracks for training or other tools",
        description="Reads run folders (RUN/flow.npz, sequence.npz, tracks.npz) and writes OUT/NAME/ "
        "per run: per-frame points, flow (metres), validity, and classes and dynamic flags where "
        "ground truth exists, as .npz, .feather (Argoverse 2 flow_labels column names), .ply "
        "(points with flow and speed; track frames) or .csv; docs/export-format.md has the layout.",
    )
    s.add_argument("runs", nargs="+", metavar="RUN", help="run folders written by `taichi-flow fit` or `batch`")
    s.add_argument(
        "--format",
        choices=("npz", "feather", "ply", "csv", "tapvid3d"),
        default="npz",
        help="file format of each frame (default npz; feather needs pyarrow; tapvid3d: the tracks only, "
        "as TAPVid-3D's npz; see docs/export-format.md)",
    )
    s.add_argument("--out", required=True, help="folder for OUT/NAME/ (one per run)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing OUT/NAME/ (default: an error)")
    s.add_argument("--no-tracks", action="store_true", help="do not export RUN/tracks.npz")
    s.add_argument(
        "--min-confidence",
        type=float,
        default=None,
        help="drop flow labels (tapvid3d: visible track steps) below this confidence",
    )
    s.add_argument("--recording", default=None, help="one RUN: " + RECORDING_HELP)
    s.set_defaults(func=cmd_export)

    s = sub.add_parser(
        "flow",
        help="write RUN/flow.npz (forward and backward flow per frame)",
        description="Reads a run folder; writes RUN/flow.npz with points_i, pixels_i, flow_i, "
        "flow_back_i (metres), and flow_image_i at every valid pixel with --full-res.",
    )
    s.add_argument("run", help="run folder written by `taichi-flow fit`")
    s.add_argument(
        "--full-res",
        action="store_true",
        help="also write flow_image_i, the forward flow (metres) at every valid depth pixel (H, W, 3)",
    )
    s.add_argument("--recording", default=None, help=RECORDING_HELP)
    s.set_defaults(func=cmd_flow)

    s = sub.add_parser(
        "track",
        help="long-horizon point tracks from a fitted run",
        description="Reads a run folder; tracks query points forward and backward in time by "
        "Euler steps with time advancing and writes tracks.npz (points (T,Q,3) metres, visible "
        "(T,Q), query_frame (Q,)), and one .ply per frame with --ply.",
    )
    g = s.add_mutually_exclusive_group()
    g.add_argument("--points", help=".npy (Q, 3) metres in frame --from-frame's coordinates")
    g.add_argument("--pixels", help=".npy (Q, 2) (row, col) pixels of frame --from-frame")
    g.add_argument("--mask", help="mask image of the object to follow in frame --from-frame")
    g.add_argument("--grid", type=int, help="a grid sample of frame --from-frame every GRID pixels")
    s.add_argument("run", help="run folder written by `taichi-flow fit`")
    s.add_argument(
        "--from-frame", type=int, default=0, help="the frame (sequence index) the query points are in (default 0)"
    )
    s.add_argument(
        "--substeps", type=int, choices=(1, 2, 4, 8), default=1, help="Euler sub-steps per frame interval (default 1)"
    )
    s.add_argument(
        "--max-tracks",
        type=int,
        default=400,
        help="at most this many tracks from --mask or the default queries (default 400)",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of the sample of query points (default 0)")
    s.add_argument(
        "--out",
        default=None,
        help="tracks file (default: RUN/tracks.npz when the run has none, else RUN/tracks-2.npz, -3, ... "
        "beside the fit's; --overwrite replaces RUN/tracks.npz)",
    )
    s.add_argument("--overwrite", action="store_true", help="without --out: replace the fit's RUN/tracks.npz")
    s.add_argument("--ply", default=None, help="folder for one .ply per frame")
    s.add_argument("--recording", default=None, help=RECORDING_HELP)
    s.set_defaults(func=cmd_track)

    s = sub.add_parser(
        "eval",
        help="score a run against ground truth, write RUN/metrics.json",
        description="Flow metrics at every pixel with ground truth (EPE, accuracy, threeway EPE, "
        "dynamic normalised EPE, per object) and track metrics, against a recording's gt/ folder "
        "or Argoverse 2 labels; or a benchmark's own files: DeepDeform .sflow/.oflow (3-D and 2-D "
        "EPE), a TAPVid-3D .npz (APD, occlusion accuracy, 3-D average Jaccard).",
    )
    s.add_argument("run", help="run folder written by `taichi-flow fit`")
    s.add_argument(
        "--gt",
        default=None,
        help="recording with ground truth (default: the run's input, at the absolute "
        "path config.json keeps; a recording with ground truth must be the one the run was fitted to, unchanged), "
        "or a benchmark's file: a DeepDeform sequence folder, a TAPVid-3D .npz",
    )
    s.add_argument(
        "--static-scene",
        action="store_true",
        help="the scene is static: score against the camera motion implied by the recording's poses",
    )
    s.add_argument(
        "--format",
        choices=("ours", "av2", "deepdeform", "tapvid3d"),
        default=None,
        help="the ground truth's format: ours (a recording's gt/), av2 (Argoverse 2 logs), deepdeform "
        "(a sequence folder's scene_flow/*.sflow, optical_flow/*.oflow, mask/), tapvid3d (an .npz); "
        "default: detected from --gt, an error when ambiguous (docs/your-data.md)",
    )
    s.add_argument(
        "--substeps",
        type=int,
        choices=(1, 2, 4, 8),
        default=1,
        help="deepdeform, tapvid3d: Euler sub-steps per frame of the tracks scored (default 1)",
    )
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser(
        "view",
        help="open RUN/recording.rrd in the Rerun viewer, serve it, or screenshot it",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=VIEW_HELP,
    )
    s.add_argument("run", help="run folder or .rrd file")
    from taichi_flow.viz.recording import add_rerun_args

    add_rerun_args(s)
    s.add_argument(
        "--bind",
        default="127.0.0.1",
        help="address --serve listens on (default 127.0.0.1: this machine only; 0.0.0.0 = every interface)",
    )
    s.add_argument("--web-port", type=int, default=9090, help="--serve: the web viewer's HTTP port (default 9090)")
    s.add_argument("--grpc-port", type=int, default=9876, help="--serve: the recording's gRPC port (default 9876)")
    s.add_argument(
        "--screenshot",
        metavar="OUT.png",
        default=None,
        help="open the recording in a headless viewer and save the default view as a PNG",
    )
    s.add_argument("--frame", type=int, default=None, help="--screenshot: the frame shown (default the first)")
    s.add_argument("--window-size", default="1280x720", help="--screenshot: the window, WxH (default 1280x720)")
    s.add_argument(
        "--dense",
        type=int,
        default=0,
        metavar="K",
        help="first rewrite RUN/recording.rrd with a display cloud of every K-th depth pixel",
    )
    s.add_argument(
        "--lossless",
        action="store_true",
        help="first rewrite RUN/recording.rrd with raw colour and float32 depth (default: JPEG, uint16 mm)",
    )
    s.add_argument("--recording", default=None, help=RECORDING_HELP)
    s.add_argument("--overwrite", action="store_true", help="--save: replace an existing file")
    s.set_defaults(func=cmd_view)
    _add_info_and_record(sub)
    from taichi_flow.app import live

    live.add_parser(sub)
    _add_quiet_after(sub)
    # the fit's options come from FitConfig, whose module imports Taichi: added when the command is used
    options.defer(sub.choices["demo"], lambda s: options.add_options(s, options.DEMO, DEMO_HELP))
    options.defer(sub.choices["fit"], lambda s: (_add_fit_options(s), options.add_options(s, ["checkpoint_every"])))
    options.defer(sub.choices["batch"], _add_fit_options)
    for sp in sub.choices.values():
        sp.formatter_class = (
            _RawDefaultsFormatter if sp.formatter_class is argparse.RawDescriptionHelpFormatter else _DefaultsFormatter
        )
    return p


class _DefaultsFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the text already states one (or the
    default is nothing: None, a flag's False)."""

    def _get_help_string(self, action):
        h = action.help or ""
        if (
            not action.option_strings
            or any(action.default is v for v in (None, False, argparse.SUPPRESS))  # 0 is a default to state
            or "default" in h.lower()
            or h == argparse.SUPPRESS
        ):
            return h
        return h + " (default: %(default)s)"


class _RawDefaultsFormatter(argparse.RawDescriptionHelpFormatter, _DefaultsFormatter):
    pass


def _os_error_path(e: OSError) -> str:
    """The path an OSError is about: the target of a rename, the folder of an atomic write's temp."""
    p = e.filename2 or e.filename
    if p is None:
        return "file system"
    p = os.fsdecode(p) if isinstance(p, bytes) else str(p)
    return os.path.dirname(p) if os.path.basename(p).startswith(".tmp-") else p


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="taichi-flow: %(message)s")
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        rc = a.func(a)
        rc = getattr(rc, "exit_code", rc)  # fit: a FitResult, 1 when the fit stopped on NaN/divergence
    except user_errors() as e:  # bad input: one line; anything else is a bug and keeps its traceback
        print(f"taichi-flow: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("taichi-flow: interrupted", file=sys.stderr)
        return 130
    except OSError as e:  # the file system refused (read-only, disk full, a folder in the way)
        print(f"taichi-flow: error: {_os_error_path(e)}: {e.strerror or e}", file=sys.stderr)
        return 2
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0  # batch: 1 when some failed


if __name__ == "__main__":
    sys.exit(main())
