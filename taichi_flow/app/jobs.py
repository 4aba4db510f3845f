"""One fit as one job: ``FitJob`` reads a recording once, decides its preprocessing once, resolves
the presets once, fits (in one piece or in chunks) and hands the fitted field, in memory, to the
writers (``pipeline.write_results``: flow.npz, tracks.npz, metrics.json, recording.rrd).

``taichi-flow fit`` (``cli.cmd_fit``), every ``taichi-flow batch`` worker (``batch.fit_one``),
``taichi-flow demo`` (``demo.run_demo``) and the Python API (``taichi_flow.fit`` given a recording)
all fit through it, so ``FitConfig(preset="auto", field="auto")`` makes the same choices
wherever it is given. A job holds plain data only (it travels to batch workers and Ray tasks).

The policy, in order (``run``):
1. ``check``: the options the fit does not hold and the paths it writes and reads, before any work.
2. ``read``: the recording opened once (``capture.open``); with ``--preset auto`` an RGB-D one gets
   the tabletop preset's preprocessing (the table plane removed), a point cloud none
   (``presets.auto_preprocess``); a known point cap is applied while reading (``early_cap``).
3. ``resolve``: ``--preset auto`` / ``--field auto`` measured on the whole input (``loop.resolve``).
4. ``fit``: ``loop.fit``, or ``chunked.fit_chunked`` with ``chunk``.
5. ``write``: the results from the fitted field in memory (a chunked fit's chunks are read back).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from taichi_flow.errors import UserError


@dataclass
class ReadOptions:
    """How a recording is read into the fitted Sequence: the options ``FitConfig`` does not hold
    (``pipeline.open_input``'s). ``workspace``: ((xmin, ymin, zmin), (xmax, ymax, zmax)) camera
    metres; ``open_options``: ``capture.open``'s ROS bag / MCAP options (depth_topic, color_topic,
    info_topic, start, end, every; None = not given)."""

    voxel: float | None = None
    depth_range: tuple | None = None
    remove_plane: bool = False
    workspace: tuple | None = None
    remove_outliers: bool = False
    open_options: dict = field(default_factory=dict)
    intrinsics: object = None
    depth_scale: float | None = None


@dataclass
class FitJob:
    """A fit of ``input`` (a recording path, a sequence .npz, an opened ``capture`` Recording or a
    ``Sequence``) with ``config`` into the run folder ``out`` (None: nothing written), and its
    outputs (``results``: flow, tracks, metrics against ``gt`` or the recording's own ground truth,
    cost.png, and ``rrd``). ``messages``: print the command's lines (what was read, the fit's
    line, what was written); ``quiet``: no phase lines and no metrics table."""

    input: object
    config: object  # FitConfig
    out: str | None = None
    read: ReadOptions = field(default_factory=ReadOptions)
    chunk: int | None = None
    overlap: int | None = None
    resume: bool = False
    gt: str | None = None
    results: bool = True
    rrd: bool = True
    full_res: bool = False
    quiet: bool = False
    messages: bool = True

    # ---- the whole job ---------------------------------------------------------------------

    def run(self, callback=None):
        """check, lock ``out``, read, resolve, fit, write -> the FitResult (a ``ChunkedResult``
        with ``chunk``); ``exit_code`` 1 on it when the fit stopped on NaN or divergence (nothing
        written after it). ``callback``: the fit loop's per-step callback."""
        self.check()
        if self.out is None:
            return self._run(callback)
        from taichi_flow.store import locks  # one writer per run folder: a second fit or batch worker is refused

        lock = locks.acquire(self.out, "taichi-flow fit" + (" --resume" if self.resume else ""))
        try:
            return self._run(callback)
        finally:
            locks.release(lock)

    def _run(self, callback):
        from taichi_flow.fitting.progress import Phases

        ph = Phases(not self.quiet)  # a line per phase as it starts; the seconds go to history.json's "phases"
        seq, rec = self.read_input(ph)
        cfg = self.resolve(seq, ph)
        res = self.fit(seq, cfg, ph, callback)
        if getattr(res, "exit_code", 0) or not self.results or self.out is None:
            return res
        self.write(res, rec, ph)
        return res

    # ---- 1. check --------------------------------------------------------------------------

    def check(self) -> None:
        """The fit's input options that FitConfig does not hold, and the paths it will write and
        read, checked before any work (a bad one would otherwise be found after the whole fit).
        Fills in ``overlap``'s default with ``chunk``."""
        r = self.read
        if r.voxel is not None and not (math.isfinite(r.voxel) and r.voxel >= 0):
            raise UserError(f"--voxel must be a finite size in metres >= 0 (0 = off), got {r.voxel}")
        if r.depth_range is not None:
            lo, hi = r.depth_range
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
                raise UserError(f"--depth-range must be finite metres with 0 <= MIN < MAX, got {lo} {hi}")
        w = r.workspace
        if w is not None:
            flat = [*w[0], *w[1]]
            if not (all(math.isfinite(v) for v in flat) and all(flat[i] < flat[i + 3] for i in range(3))):
                got = " ".join(map(str, flat))
                raise UserError(f"--workspace must be finite metres with each MIN < MAX, got {got}")
        if self.gt is not None and not os.path.exists(self.gt):
            raise UserError(f"--gt {self.gt}: no such file or folder")
        gt_dir = self.gt or (self.input if isinstance(self.input, str) else None)
        if self.results and self.out is not None and gt_dir and os.path.isdir(os.path.join(gt_dir, "gt")):
            from capture.groundtruth import load_gt

            load_gt(gt_dir).object_names()  # the ground truth the fit is scored against: its whole layout, now
        window = self.config.objective.window
        if self.chunk is not None or self.overlap is not None:
            from taichi_flow.fitting.chunked import check_chunking, default_overlap, margin_note

            if self.chunk is None:
                raise UserError("--overlap needs --chunk")
            if self.out is None:
                raise UserError("a chunked fit writes its chunks into a run folder: give out")
            try:
                self.overlap = default_overlap(self.chunk, window) if self.overlap is None else self.overlap
                check_chunking(self.chunk, self.overlap)
            except ValueError as e:
                raise UserError(str(e)) from None
            if margin_note(self.overlap, window):
                _note(self, f"note: {margin_note(self.overlap, window)}")
        elif self.resume and self.out is not None and os.path.isfile(os.path.join(self.out, "chunks.json")):
            try:
                with open(os.path.join(self.out, "chunks.json")) as f:
                    d = json.load(f)
                how = f"--chunk {int(d['chunk'])} --overlap {int(d['overlap'])}"
            except (OSError, ValueError, KeyError, TypeError):
                how = "--chunk N --overlap K as it was started"
            raise UserError(f"--resume: {self.out} holds a chunked fit (chunks.json); resume it with {how}")
        if self.out is None:
            return
        if os.path.exists(self.out) and not os.path.isdir(self.out):
            raise UserError(f"--out {self.out}: exists and is not a folder")
        if (
            not self.resume
            and os.path.isdir(self.out)
            and [n for n in os.listdir(self.out) if not n.startswith(".taichi-flow")]
        ):
            raise UserError(
                f"--out {self.out}: the run folder exists and is not empty; choose another --out or pass --resume"
            )
        check_writable(self.out, "--out")

    # ---- 2. read ---------------------------------------------------------------------------

    def read_input(self, ph=None):
        """(Sequence, Recording or None): the input read once, preprocessed as the fit's options
        and ``--preset auto`` say (module docstring, 2), with the command's notes."""
        from capture.sequence import Sequence

        from taichi_flow.app import pipeline

        t_read = time.perf_counter()
        if isinstance(self.input, Sequence):
            return self.input, None
        if ph is not None:
            ph.say(f"reading and preprocessing {_name(self.input)}")
        r = self.read
        given = os.fspath(self.input) if isinstance(self.input, os.PathLike) else self.input
        path = given if isinstance(given, str) else given.path  # a path, or an opened Recording's
        rec = None if isinstance(given, str) else given
        if rec is None and not (os.path.isfile(path) and path.endswith(".npz")):  # a sequence .npz: no recording
            import capture

            rec = capture.open(path, **pipeline.capture_options(r.open_options, r.intrinsics, r.depth_scale))
        remove_plane, plane_distance = r.remove_plane, None
        if self.config.preset == "auto" and not remove_plane and rec is not None:
            from taichi_flow.fitting import presets

            auto_pre = presets.auto_preprocess(getattr(rec, "is_rgbd", False))
            remove_plane, plane_distance = auto_pre.get("remove_plane", False), auto_pre.get("plane_distance")
        seq, rec = pipeline.open_input(
            path,
            preset=self.config.preset,
            voxel_size=r.voxel,
            seed=self.config.seed,
            remove_plane=remove_plane,
            plane_distance=plane_distance,
            depth_range=r.depth_range,
            workspace=r.workspace,
            remove_outliers=r.remove_outliers,
            open_options=r.open_options,
            fit_cap=early_cap(self.config),
            intrinsics=r.intrinsics,
            depth_scale=r.depth_scale,
            recording=rec,
        )
        if ph is not None:
            ph.add("open_preprocess", time.perf_counter() - t_read)
            ph.say(f"read {len(seq)} frames, {int(np.mean(seq.num_points))} points per frame on average", phase=False)
        from capture.preprocess import describe_depth_range

        drange = describe_depth_range(seq.meta.get("preprocessing") or {})
        if drange:
            _note(self, drange)
        for note in getattr(rec, "notes", []):
            _note(self, f"note: {rec.path}: {note}")
        fr = seq.recording_frames
        gaps = [j for a_, b_ in zip(fr, fr[1:]) for j in range(a_ + 1, b_)]
        if rec is not None and gaps:
            _note(
                self,
                f"note: {rec.path}: recording frame(s) {gaps} are not fitted (empty or not selected); "
                "the field's time input spans each gap (docs/objective.md §1), and pairs across a gap are not scored",
            )
        return seq, rec

    # ---- 3. resolve ------------------------------------------------------------------------

    def resolve(self, seq, ph=None):
        """The job's FitConfig with ``auto`` resolved against ``seq`` (printed; kept in config.json)."""
        from taichi_flow.fitting.loop import describe, resolve

        cfg = self.config
        if cfg.resolved:
            return cfg
        from taichi_flow.fitting.progress import Phases

        ph = ph if ph is not None else Phases(False)
        with ph.phase("motion_estimate", "motion estimate: how far the points move between frames"):
            try:
                cfg = resolve(cfg, seq)
            except ValueError as e:
                raise UserError(f"{_name(self.input)}: {e}") from None
        from taichi_flow.app.options import unused_in

        unused = unused_in(self.config, cfg.field)  # an option the field chosen from the data does not use
        if unused:
            raise UserError(unused)
        _note(self, describe(cfg))
        return cfg

    # ---- 4. fit ----------------------------------------------------------------------------

    def fit(self, seq, cfg, ph=None, callback=None):
        """``loop.fit`` (or ``chunked.fit_chunked``) of ``seq`` with the resolved ``cfg``; prints
        the fit's line; ``exit_code`` 1 when it stopped on NaN or divergence."""
        from taichi_flow.fitting.loop import fit

        if self.chunk is not None and len(seq) > self.chunk:
            from taichi_flow.fitting import chunked

            res = chunked.fit_chunked(
                seq,
                cfg,
                chunk=self.chunk,
                overlap=self.overlap,
                out=self.out,
                callback=callback,
                phases=ph,
                resume=self.resume,
            )
            chunks = (
                f" in {len(res.plan)} chunks of {self.chunk} frames (overlap {self.overlap}) over {len(seq)} frames"
            )
        else:  # a recording no longer than one chunk is one ordinary fit
            res = fit(seq, cfg, out=self.out, resume=self.resume, callback=callback, phases=ph)
            chunks = ""
        kept = (
            "kept the last weights"
            + (
                f" (last epoch's cost {res.best_cost:.5f})"
                if res.best_epoch >= 0
                else " (shorter than one epoch: no epoch cost)"
            )
            if cfg.stop == "plateau"
            else f"best epoch {res.best_epoch} (cost {res.best_cost:.5f})"
            if res.best_epoch >= 0
            else "kept the last weights (shorter than one epoch)"
        )
        _say(
            self,
            f"fit: {res.steps} steps{chunks} in {res.seconds:.1f} s ({res.history['seconds_per_step']:.3f} s/step) "
            f"on {res.arch}; stopped by {res.stop_reason}; {kept}",
        )
        if res.stop_reason in ("nan", "diverged"):
            _note(
                self,
                f"error: {res.history.get('error')}; no flow, tracks or metrics written "
                f"(lower --lr or check the options; {self.out}/field.npz holds the last good weights)",
                always=True,
            )
            res.exit_code = 1
        return res

    # ---- 5. write --------------------------------------------------------------------------

    def write(self, res, rec, ph=None):
        """flow, tracks, metrics (against ``gt``, or the recording's own ground truth), cost.png and
        recording.rrd from the fitted field (``run_of``) -> (paths written, metrics or None)."""
        from taichi_flow.app import pipeline
        from taichi_flow.scoring.metrics import format_table

        run = run_of(res)
        gt_path = self.gt or (rec.path if rec is not None and getattr(rec, "has_gt", False) else None)
        written, metrics = pipeline.write_results(
            run, rec, full_res=self.full_res, rrd=self.rrd, gt_path=gt_path, phases=ph
        )
        if metrics and not self.quiet and self.messages:
            print(format_table(metrics))
        fields = ("chunks.json",) if os.path.exists(os.path.join(self.out, "chunks.json")) else ("field.npz",)
        paths = [os.path.join(self.out, f) for f in fields] + written
        _say(self, "wrote " + ", ".join(os.path.relpath(p) for p in paths))
        return written, metrics


def run_of(res):
    """The Run of a fit's result, without reading back what it holds: its field, units, points and
    history as fitted (config.json from the run folder). A chunked fit's field is read back
    (``load_run``: one field over the chunks' folders)."""
    from taichi_flow.fitting.loop import FitResult
    from taichi_flow.runs.run import Run, load_run
    from taichi_flow.store.folder import RunFolder

    if not isinstance(res, FitResult):
        return load_run(res.out)
    seq = res.sequence
    return Run(
        path=res.out,
        config=RunFolder(res.out).read_config(),
        field=res.field,
        units=res.units,
        sequence=seq,
        num_frames=len(seq),
        poses=seq.poses if res.config.use_poses else None,
        history=res.history,
        best_epoch=res.best_epoch,
    )


def early_cap(cfg):
    """The fit's point cap when it is known before the fit (not with --preset auto, whose motion
    estimate reads the uncapped points): applied while reading, it gives the fit's own subset."""
    if cfg.preset == "auto":
        return None
    try:
        return cfg.points_cap
    except ValueError:
        return None


def check_writable(path: str, what: str = "") -> None:
    """Before any work: ``path`` (a folder, made if missing) can be written into. Tries a real
    temp file (permission bits say nothing for root or for a read-only mount)."""
    import tempfile

    d = os.path.abspath(path)
    while not os.path.exists(d):
        d = os.path.dirname(d)
    label = f"{what} {path}" if what else path
    if not os.path.isdir(d):
        raise UserError(f"{label}: cannot be made, {d} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=d)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise UserError(f"{label}: not writable ({e.strerror or e})") from None


def for_recording(job: FitJob, input_path: str, out: str, *, resume: bool, quiet: bool) -> FitJob:
    """A batch's job (its options, no input) for one recording: ``input_path`` into ``out``."""
    cfg = replace(job.config, progress=not quiet)
    return replace(job, input=input_path, out=out, resume=resume, quiet=quiet, config=cfg, gt=None)


def _name(x) -> str:
    return str(getattr(x, "path", x))


def _say(job: FitJob, msg: str) -> None:
    if job.messages:
        print(msg)


def _note(job: FitJob, msg: str, always: bool = False) -> None:
    if job.messages or always:
        print(f"taichi-flow: {msg}", file=sys.stderr)


__all__ = ["FitJob", "ReadOptions", "run_of", "early_cap", "check_writable", "for_recording"]
