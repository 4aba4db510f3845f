"""Fitting a field to a Sequence: the optimiser loop of EULERFLOW_SPEC §3.1.

Adam (PyTorch's defaults), lr 8e-5 constant by default; one epoch is one pass over all windows
in a fresh permutation seeded by the epoch index (``np.random.default_rng(epoch)``, as the
authors); early stopping on the epoch-mean cost (patience 150 epochs, min_delta 0.001); the
weights of the best epoch (lowest epoch cost) are kept and used. Checkpoints let ``resume``
continue a killed fit exactly where its last checkpoint was taken; a step or time budget ends a
fit early (and leaves a checkpoint to resume from). NaN or divergence stops with a clear
message and keeps the last good weights.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field as dc_field

import numpy as np

from . import kernels, runtime
from .objective import Objective, ObjectiveConfig
from .optim import Adam, learning_rate
from capture.files import atomic_savez, atomic_write_text
from capture.sequence import Sequence
from ..units import PRESET_SCALE, Units


class FitError(RuntimeError):
    """A fit could not start or was stopped by a bad state (NaN, divergence, bad checkpoint)."""


@dataclass
class FitConfig:
    preset: str = "tabletop"  # tabletop (scale 35) or lidar (scale 1)
    scale: float | None = None  # model units per metre; None = the preset's
    center: bool = False  # subtract the sequence's centroid before scaling (authors: no)
    field: str = "mlp"
    depth: int = 8
    width: int = 128
    field_options: dict = dc_field(default_factory=dict)  # extra options of the field kind
    epochs: int = 1000
    max_steps: int | None = None
    max_seconds: float | None = None
    lr: float = 8e-5
    lr_schedule: str = "constant"
    lr_min: float = 0.0
    lr_warmup: int = 0
    schedule_steps: int | None = None  # horizon of a decaying schedule (default: the step budget)
    patience: int = 150
    min_delta: float = 0.001
    seed: int = 0
    arch: str = "auto"
    fp: int = 32
    max_points: int | None = None  # seeded cap on points per frame
    use_poses: bool = False  # fit in the common frame given by sequence.poses
    checkpoint_every: int = 30  # epochs (the authors save every 30)
    checkpoint_seconds: float = 120.0  # and at least this often in wall-clock time
    divergence_cost: float = 1e6  # a window cost above this stops the fit
    objective: ObjectiveConfig = dc_field(default_factory=ObjectiveConfig)
    progress: bool = True

    def __post_init__(self):
        if isinstance(self.objective, dict):
            self.objective = ObjectiveConfig(**self.objective)
        if self.preset not in PRESET_SCALE:
            raise ValueError(f"unknown preset {self.preset!r}; choose from {', '.join(PRESET_SCALE)}")
        for name in ("epochs", "depth", "width", "patience", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")
        if self.max_points is not None and self.max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {self.max_points}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")

    @property
    def model_scale(self) -> float:
        return float(self.scale) if self.scale is not None else PRESET_SCALE[self.preset]

    def field_config(self) -> dict:
        if self.field == "mlp":
            return {"kind": "mlp", "depth": self.depth, "width": self.width, **self.field_options}
        opts = dict(self.field_options)
        if self.field == "grid" and self.preset == "lidar" and self.scale is None:
            # finer than the tabletop default (2.8, 1.4, 0.7 model units): chosen on the shared
            # Argoverse 2 pair (BENCHMARKS.md), where it lowered dynamic normalised EPE 0.422 -> 0.410
            opts.setdefault("cells", [2.0, 1.0, 0.5])
        return {"kind": self.field, **opts}

    def as_dict(self) -> dict:
        d = asdict(self)
        d["objective"] = self.objective.as_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


@dataclass
class FitResult:
    field: object  # the fitted Field holding the best epoch's weights
    units: Units
    sequence: Sequence  # the points that were fitted (after the point cap)
    config: FitConfig
    history: dict
    best_epoch: int
    best_cost: float
    steps: int
    seconds: float
    stop_reason: str
    arch: str
    out: str | None = None


def cap_points(seq: Sequence, max_points: int | None, seed: int) -> Sequence:
    """A seeded random cap on points per frame (deterministic for a seed)."""
    if max_points is None or all(n <= max_points for n in seq.num_points):
        return seq
    picks = []
    for i, n in enumerate(seq.num_points):
        rng = np.random.default_rng([seed, i])
        picks.append(np.sort(rng.choice(n, size=max_points, replace=False)) if n > max_points else np.arange(n))
    sel = lambda lst: None if lst is None else [a[k] for a, k in zip(lst, picks)]
    return Sequence(points=sel(seq.points), times=seq.times, colors=sel(seq.colors), pixels=sel(seq.pixels),
                    intrinsics=seq.intrinsics, image_size=seq.image_size, poses=seq.poses, source=seq.source,
                    point_data={k: sel(v) for k, v in seq.point_data.items()},
                    meta={**seq.meta, "max_points": max_points, "cap_seed": seed})


def model_frames(seq: Sequence, units: Units, use_poses: bool) -> list:
    """Each frame's points in model units (float64 NumPy (N_i, 3))."""
    return [units.to_model(seq.to_common(i) if use_poses else seq.points[i]) for i in range(len(seq))]


def make_units(seq: Sequence, cfg: FitConfig) -> Units:
    offset = np.zeros(3)
    if cfg.center:
        allp = np.concatenate([seq.to_common(i) if cfg.use_poses else seq.points[i] for i in range(len(seq))])
        offset = allp.mean(0)
    return Units(scale=cfg.model_scale, offset=offset)


def _init_runtime(cfg: FitConfig) -> dict:
    if runtime.is_initialized() and cfg.arch == "auto" and runtime.info()["fp"] == cfg.fp:
        return runtime.info()
    return runtime.init(cfg.arch, cfg.fp)


class _Progress:
    def __init__(self, enabled, total):
        self.bar = None
        if enabled:
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="step", dynamic_ncols=True, leave=True)

    def update(self, n, **post):
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(post, refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def fit(sequence: Sequence, config: FitConfig | None = None, *, out: str | None = None,
        resume: bool = False, callback=None) -> FitResult:
    """Fit a field to ``sequence``. With ``out``, write the run folder of DESIGN.md there
    (config.json, field.npz, sequence.npz, history.json, checkpoint.npz). ``callback(step,
    field, info)`` is called after every optimiser step (for evaluation curves)."""
    from .fields import make_field
    from ..run import write_field_file

    cfg = config or FitConfig()
    if len(sequence) < 2:
        raise FitError(f"a fit needs at least 2 frames, the sequence has {len(sequence)}")
    seq = cap_points(sequence, cfg.max_points, cfg.seed)
    if min(seq.num_points) == 0:
        raise FitError(f"frame {int(np.argmin(seq.num_points))} has no points")
    if cfg.use_poses and seq.poses is None:
        raise FitError("use_poses was asked for but the sequence has no poses")
    rt = _init_runtime(cfg)
    units = make_units(seq, cfg)
    frames_np = model_frames(seq, units, cfg.use_poses)
    field = make_field(cfg.field_config(), seed=cfg.seed, frames=frames_np)
    frames = [kernels.from_numpy(p) for p in frames_np]
    obj = Objective(field, frames, cfg.objective)
    opt = Adam(field.params, field.grads, lr=cfg.lr)
    nw = obj.num_windows

    st = dict(epoch=0, pos=0, step=0, epoch_sum=0.0, best_cost=math.inf, best_epoch=-1, es_best=math.inf,
              es_bad=0, elapsed=0.0)
    history = {"epoch_cost": [], "epoch_seconds": [], "epoch_steps": [], "step_cost": [], "lr": [],
               "seconds_per_step": None, "windows_per_epoch": nw}
    best_params = field.params.to_numpy()
    ckpt_path = os.path.join(out, "checkpoint.npz") if out else None
    if out:
        _prepare_out(out, resume)
    if resume:
        if not ckpt_path or not os.path.exists(ckpt_path):
            raise FitError(f"--resume: no checkpoint at {ckpt_path}")
        best_params = _load_checkpoint(ckpt_path, cfg, field, opt, st, history)
    if out:
        _write_config(out, cfg, rt, seq, units, field)
        if not os.path.exists(os.path.join(out, "sequence.npz")):
            seq.save(os.path.join(out, "sequence.npz"))

    max_steps = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * nw
    total_steps = min(max_steps, cfg.epochs * nw)
    bar = _Progress(cfg.progress, total_steps)
    bar.update(st["step"])
    t_start = time.perf_counter() - st["elapsed"]
    t_epoch, steps_epoch0 = time.perf_counter(), st["step"]
    t_ckpt = time.perf_counter()
    stop_reason = None
    last_good = kernels.ndarray(field.params.shape)  # the weights of the last step with a good cost
    kernels.copy1d(last_good, field.params)

    def checkpoint():
        if ckpt_path:
            st["elapsed"] = time.perf_counter() - t_start
            _save_checkpoint(ckpt_path, cfg, field, opt, st, history, best_params)

    order = np.random.default_rng(st["epoch"]).permutation(nw)
    grads_zero = False  # Adam zeroes the gradient after each update
    last_rows = (0, int(field.params.shape[0]))  # the rows the last update changed
    while stop_reason is None:
        if st["step"] >= max_steps:
            stop_reason = "max_steps"
            break
        if cfg.max_seconds is not None and time.perf_counter() - t_start >= cfg.max_seconds:
            stop_reason = "max_seconds"
            break
        a = int(order[st["pos"]])
        field.reset_tape()
        if not grads_zero:
            field.zero_grad()
        cost = obj.window_cost(a)
        rows = field.touched_params()  # the gradient is zero outside (the grid: other frames)
        gnorm = opt.grad_norm(rows)
        if not (math.isfinite(cost) and math.isfinite(gnorm)) or cost > cfg.divergence_cost:
            stop_reason = "nan" if not math.isfinite(cost + gnorm) else "diverged"
            # the last update changed only its rows, and last_good holds them from before it
            kernels.copy_range(field.params, last_good, *last_rows)
            break
        lr = learning_rate(cfg.lr_schedule, cfg.lr, st["step"], cfg.schedule_steps or total_steps, min_lr=cfg.lr_min,
                           warmup=cfg.lr_warmup)
        opt.step(lr, keep=last_good, zero_grad=True, rows=rows)  # last_good[rows] = the weights that gave this cost
        grads_zero, last_rows = True, rows
        st["step"] += 1
        st["pos"] += 1
        st["epoch_sum"] += cost
        history["step_cost"].append(float(cost))
        if callback is not None and callback(st["step"], field, {"cost": cost, "epoch": st["epoch"], "window": a}):
            stop_reason = "callback"
        if st["pos"] == nw:  # end of an epoch
            mean = st["epoch_sum"] / nw
            now = time.perf_counter()
            history["epoch_cost"].append(mean)
            history["epoch_seconds"].append(now - t_epoch)
            history["epoch_steps"].append(st["step"] - steps_epoch0)
            history["lr"].append(lr)
            t_epoch, steps_epoch0 = now, st["step"]
            if mean < st["best_cost"]:
                st["best_cost"], st["best_epoch"] = mean, st["epoch"]
                best_params = field.params.to_numpy()
            if mean < st["es_best"] - cfg.min_delta:
                st["es_best"], st["es_bad"] = mean, 0
            else:
                st["es_bad"] += 1
            st["epoch"] += 1
            st["pos"] = 0
            st["epoch_sum"] = 0.0
            order = np.random.default_rng(st["epoch"]).permutation(nw)
            if st["es_bad"] >= cfg.patience:
                stop_reason = "early_stopping"
            elif st["epoch"] >= cfg.epochs:
                stop_reason = "epochs"
            if st["epoch"] % cfg.checkpoint_every == 0 or now - t_ckpt > cfg.checkpoint_seconds:
                checkpoint()
                t_ckpt = now
        elapsed = time.perf_counter() - t_start
        bar.update(1, cost=f"{cost:.4f}", epoch=st["epoch"], **{"steps/s": f"{st['step'] / max(elapsed, 1e-9):.2f}"})
    bar.close()
    seconds = time.perf_counter() - t_start
    history["seconds_per_step"] = seconds / max(st["step"], 1)
    history["stop_reason"] = stop_reason
    if stop_reason in ("nan", "diverged"):
        msg = (f"fit stopped at step {st['step']} (epoch {st['epoch']}): the cost became "
               f"{'NaN or infinite' if stop_reason == 'nan' else 'too large'}; keeping the last good weights")
        history["error"] = msg
        import logging
        logging.getLogger("taichi_flow").error(msg)
    if stop_reason not in ("nan", "diverged"):
        checkpoint()  # a budget stop leaves a checkpoint that --resume continues from
    if st["best_epoch"] >= 0:
        field.load_params(best_params)  # the best epoch's weights are the result (§8.8)
    # else: no full epoch yet; the current (last good) weights are the result
    result = FitResult(field=field, units=units, sequence=seq, config=cfg, history=history,
                       best_epoch=st["best_epoch"], best_cost=st["best_cost"], steps=st["step"],
                       seconds=seconds, stop_reason=stop_reason, arch=rt["arch"], out=out)
    if out:
        write_field_file(os.path.join(out, "field.npz"), result)
        atomic_write_text(os.path.join(out, "history.json"), json.dumps(history, indent=1))
    return result


# ---- run-folder plumbing --------------------------------------------------------------

def _prepare_out(out: str, resume: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise FitError(f"{out}: exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out) and not resume:
        raise FitError(f"{out}: the run folder exists and is not empty; choose another --out or pass --resume")
    os.makedirs(out, exist_ok=True)


def _write_config(out, cfg, rt, seq, units, field):
    import taichi as ti
    versions = {"taichi": ".".join(map(str, ti.__version__)), "numpy": np.__version__}
    doc = {"fit": cfg.as_dict(), "arch": rt["arch"], "fp": rt["fp"], "seed": cfg.seed,
           "field": field.config(), "units": units.as_dict(), "num_frames": len(seq),
           "num_points": seq.num_points, "source": seq.source, "versions": versions,
           "time_feature": "idx / (num_frames - 1) - 0.5"}
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(doc, indent=1))


def _save_checkpoint(path, cfg, field, opt, st, history, best_params):
    arrays = {"params": field.params.to_numpy(), "best_params": best_params, **opt.state(),
              "state": np.array(json.dumps(st)), "history": np.array(json.dumps(history)),
              "fit_config": np.array(json.dumps(cfg.as_dict())), "field_config": np.array(json.dumps(field.config()))}
    atomic_savez(path, arrays)


def _load_checkpoint(path, cfg, field, opt, st, history):
    try:
        z = np.load(path, allow_pickle=False)
        saved_field = json.loads(str(z["field_config"]))
        saved_cfg = json.loads(str(z["fit_config"]))
    except Exception as e:  # noqa: BLE001
        raise FitError(f"{path}: not a readable checkpoint ({e})") from None
    if saved_field != field.config():
        raise FitError(f"{path}: the checkpoint holds a {saved_field} field, this fit builds {field.config()}")
    for k in ("seed", "preset", "scale", "max_points", "lr", "lr_schedule", "use_poses", "center"):
        if saved_cfg.get(k) != getattr(cfg, k):
            raise FitError(f"{path}: the checkpoint was made with {k}={saved_cfg.get(k)!r}, this fit has {getattr(cfg, k)!r}")
    if saved_cfg.get("objective") != cfg.objective.as_dict():
        raise FitError(f"{path}: the checkpoint was made with another objective configuration")
    field.load_params(z["params"])
    opt.load_state({k: z[k] for k in ("adam_m", "adam_v", "adam_t")})
    st.update(json.loads(str(z["state"])))
    history.update(json.loads(str(z["history"])))
    return z["best_params"]
