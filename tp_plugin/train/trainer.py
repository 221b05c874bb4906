"""`train(cfg, run_dir)`: the loop behind `tp train`.

A run folder holds ``config.json`` (the resolved TrainConfig), ``class_stats.json`` (class frequencies
of the training targets, weights and priors), ``metrics.jsonl`` (one JSON object per logged step and
per evaluation), ``checkpoints/`` (weights as safetensors + the training state, the last N),
``best.safetensors`` / ``best.json`` (the best checkpoint by val NDS), ``last.safetensors`` and
``loss_curve.png``. Every file is written atomically. ``resume`` continues exactly: weights,
optimiser, schedule, RNG states and the sampler position come back, so steps n+1.. equal an
uninterrupted run's.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tp_plugin.atomic import write_text_atomic
from tp_plugin.models.head import AnchorFreeHead
from tp_plugin.models.protocol import DetectorModule, check_detector
from tp_plugin.models.weights import CheckpointError, save_weights, transfer_weights
from tp_plugin.registries import DATASETS, MODELS, load_builtins

from .batches import Collator, TrainFrames, inputs_to, scans_read, targets_to
from .checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from .config import TrainConfig, train_config_dict, validate_train_config
from .evaluate import evaluate_model
from .frames import frame_source
from .gt_sampling import ObjectBank
from .losses import class_weights, detection_loss, init_class_bias
from .render_cache import RenderCache
from .sampling import TrainBatchSampler, seed_worker
from .setup import (
    DistInfo,
    class_frequencies,
    freeze_modules,
    frozen_norms,
    init_distributed,
    make_optimizer,
    make_scheduler,
    set_train_mode,
    sync_batchnorm_except_masked,
)


class TrainError(ValueError):
    """A run that cannot start or continue: one-line message (bad run folder, config mismatch...)."""


class _ForwardTrain(nn.Module):
    """`forward(inputs) == model.forward_train(inputs, grad_steps=m)`, so DDP sees the training forward."""

    def __init__(self, model: DetectorModule, grad_steps: int | None) -> None:
        super().__init__()
        self.model = model
        self.grad_steps = grad_steps

    def forward(self, inputs: Any) -> Any:
        grad = self.grad_steps if self.model.state_kind == "hidden" else None
        return self.model.forward_train(inputs, grad_steps=grad)


def default_cache_dir() -> Path:
    return Path(os.environ.get("TP_CACHE_DIR") or Path.home() / ".cache" / "tp-plugin" / "render")


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as out:
        out.write(json.dumps(record) + "\n")


def _drop_records_after(path: Path, step: int) -> None:
    """Keep metrics.jsonl's records up to `step` (the checkpoint a resume starts from): the steps an
    interrupted process logged after it are trained again, and each step keeps one record."""
    if not path.is_file():
        return
    lines = path.read_text(encoding="utf-8").splitlines()
    kept = [line for line in lines if line.strip() and int(json.loads(line).get("step", 0)) <= step]
    if len(kept) != len(lines):
        write_text_atomic(path, "".join(line + "\n" for line in kept))


def _log(msg: str, dist: DistInfo) -> None:
    if dist.is_main:
        print(msg, file=sys.stderr, flush=True)


def prepare_run(cfg_data: dict[str, Any] | None, run_dir: Path, resume: bool) -> TrainConfig:
    """The run's config: written to run_dir/config.json for a new run, read back (and checked) on resume."""
    cfg_file = run_dir / "config.json"
    if resume:
        if not cfg_file.is_file():
            raise TrainError(f"--resume {run_dir}: no config.json there (not a tp train run folder)")
        saved = json.loads(cfg_file.read_text())
        if cfg_data is not None:
            asked = train_config_dict(validate_train_config(cfg_data))
            diff = [k for k in sorted(set(asked) | set(saved)) if asked.get(k) != saved.get(k)]
            if diff:
                raise TrainError(f"--resume {run_dir}: the given config differs from the run's in "
                                 f"{', '.join(diff)}; resume without a config or start a new run")
        return validate_train_config(saved)
    cfg = validate_train_config(cfg_data or {})
    if cfg_file.exists() and (latest_checkpoint(run_dir) is not None or (run_dir / "metrics.jsonl").exists()):
        raise TrainError(f"--out {run_dir} already holds a run (config.json); use --resume {run_dir} or another --out")
    # a folder with a config.json but no step (a run refused at setup) is taken over
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(cfg_file, json.dumps(train_config_dict(cfg), indent=2) + "\n")
    return cfg


def _device_of(cfg_data: dict[str, Any] | None, run_dir: Path, resume: bool) -> str:
    """The run's device before anything is validated (it picks the process group's backend)."""
    data = cfg_data
    if data is None and resume and (run_dir / "config.json").is_file():
        try:
            data = json.loads((run_dir / "config.json").read_text())
        except (OSError, ValueError):
            data = None
    device = data.get("device", "cpu") if isinstance(data, dict) else "cpu"
    return device if isinstance(device, str) else "cpu"


def train(cfg_data: dict[str, Any] | None, run_dir: str | Path, *, resume: bool = False,
          progress: bool = True, on_step: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train (or resume) a run; returns the final record (step, best NDS, last eval). See the module docstring."""
    load_builtins()
    run_dir = Path(run_dir)
    dist = init_distributed(_device_of(cfg_data, run_dir, resume))
    if dist.is_main:
        cfg = prepare_run(cfg_data, run_dir, resume)
    if dist.distributed:
        import torch.distributed as tdist

        tdist.barrier()
        if not dist.is_main:
            cfg = prepare_run(None, run_dir, True)
    return _Run(cfg, run_dir, dist, resume, progress, on_step).fit()


class _Run:
    """One training run's state; `fit` is the loop."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, dist: DistInfo, resume: bool, progress: bool,
                 on_step: Callable[[dict[str, Any]], None] | None) -> None:
        self.cfg, self.run_dir, self.dist, self.progress, self.on_step = cfg, run_dir, dist, progress, on_step
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        self.device = torch.device(f"cuda:{dist.local_rank}" if cfg.device == "cuda" and dist.distributed
                                   else cfg.device)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        resolved = train_config_dict(cfg)
        self.model = MODELS.build(resolved["model"])
        check_detector(self.model, cfg.model.type_name or "")
        self.metrics_file = run_dir / "metrics.jsonl"
        self.train_ds = DATASETS.build(resolved["train_data"])
        self.val_ds = DATASETS.build(resolved["val_data"])
        cache_root = Path(cfg.data.cache_dir) if cfg.data.cache_dir else default_cache_dir()
        try:
            self.train_cache = frame_source(self.train_ds, cache_root, cfg.data.cache_margin)
            self.val_cache = frame_source(self.val_ds, cache_root, cfg.data.cache_margin)
        except TypeError as exc:
            raise TrainError(f"train_data / val_data: {exc}") from None
        self.skipped_frames = 0  # unreadable frames replaced so far (datasets read from disk)
        self.elapsed_before = 0.0  # seconds the processes before a resume trained (to its checkpoint)
        self._start = time.perf_counter()  # this process's clock: fit() restarts it; max_minutes bounds it
        self.k_range = (cfg.cycle.k_min, cfg.cycle.k_max) if self.model.state_kind == "hidden" else (0, 0)
        self.transfer_report: dict[str, Any] | None = None
        if cfg.transfer.init_from and not resume:
            self._init_from(cfg.transfer.init_from)
        if dist.distributed and self.device.type == "cuda":
            sync_batchnorm_except_masked(self.model)  # before freezing, moving and the optimiser
        try:
            self.frozen = freeze_modules(self.model, cfg.transfer.freeze)
        except ValueError as exc:
            raise TrainError(str(exc)) from None
        self.frozen_bn = frozen_norms(self.model, self.frozen)
        self._prewarm()  # with every core, before the class statistics read the first frames
        self.stats = self._class_stats()
        self.class_weights = class_weights(self.stats["frequencies"], cfg.loss.class_weight_power).to(self.device)
        self.model.to(self.device)
        self.scaler = torch.amp.GradScaler(enabled=cfg.amp and self.device.type == "cuda")
        self.optimizer = make_optimizer(self.model, cfg.optim)
        self.scheduler = make_scheduler(self.optimizer, cfg.steps, cfg.schedule)
        try:
            self.sampler = TrainBatchSampler(len(self.train_ds), cfg.batch_size, seed=cfg.seed, k_range=self.k_range,
                                             rank=dist.rank, world_size=dist.world_size)
        except ValueError as exc:
            raise TrainError(f"train_data / batch_size: {exc}") from None
        self.step, self.best = 0, {"nds": -1.0, "step": None}
        self._bank: ObjectBank | None = None
        if resume:
            self._resume()
        self.forward: nn.Module = _ForwardTrain(self.model, cfg.cycle.grad_steps)  # DDP wraps it under torchrun
        if dist.distributed:
            from torch.nn.parallel import DistributedDataParallel

            # a k = 0 batch leaves the aux head without gradient: let DDP look for unused parameters then
            unused = self.k_range[0] == 0 and getattr(self.model, "aux_head", None) is not None
            self.forward = DistributedDataParallel(
                self.forward, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=unused)

    # -- setup ------------------------------------------------------------------------------------
    def _init_from(self, path: str) -> None:
        try:
            report = transfer_weights(self.model, path, widen=self.cfg.transfer.widen)
        except CheckpointError as exc:
            raise TrainError(f"transfer.init_from: {exc}") from None
        self.transfer_report = report.to_dict()
        _log(f"init_from {path}: {report.summary()}", self.dist)
        if self.dist.is_main:
            write_text_atomic(self.run_dir / "transfer.json", json.dumps(self.transfer_report, indent=2) + "\n")

    def _class_stats(self) -> dict[str, Any]:
        """Class frequencies of the training targets: computed once, stored in the run, reused on resume."""
        path = self.run_dir / "class_stats.json"
        if path.is_file():
            return json.loads(path.read_text())
        n = min(self.cfg.prior_frames, len(self.train_ds))
        frames = (self.train_cache.frame(i, scans_read(self.model, self.k_range[1])).frame for i in range(n))
        freq = class_frequencies(frames, self.model.head_grid)
        stats = {"frequencies": freq.tolist(), "frames": n,
                 "weights": class_weights(freq, self.cfg.loss.class_weight_power).tolist()}
        head = getattr(self.model.dense, "head", None)  # plugin models may have another head: left as built
        transferred = self.transfer_report is not None and any(
            name == "dense.head.cls.weight" for name in self.transfer_report.get("transferred", []))
        initialise = False
        if isinstance(head, AnchorFreeHead) and not transferred:
            init_class_bias(head, freq)
            initialise = True
        stats["bias_initialised"] = initialise
        if self.dist.is_main:
            write_text_atomic(path, json.dumps(stats, indent=2) + "\n")
        return stats

    def _resume(self) -> None:
        latest = latest_checkpoint(self.run_dir)
        if latest is None:
            raise TrainError(f"--resume {self.run_dir}: no checkpoint in {self.run_dir / 'checkpoints'}")
        try:
            state = load_checkpoint(latest, self.model, self.optimizer, self.scheduler)
        except CheckpointError as exc:
            raise TrainError(f"--resume: {exc}") from None
        self.step = int(state["step"])
        self.best = dict(state.get("best", self.best))
        self.skipped_frames = int(state.get("skipped_frames", 0))
        self.elapsed_before = float(state.get("elapsed_s", 0.0))
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.sampler.load_state_dict(state["sampler"])
        if self.dist.is_main:
            _drop_records_after(self.metrics_file, self.step)
        _log(f"resumed {self.run_dir} at step {self.step} from {latest.name}", self.dist)

    def _loader(self) -> torch.utils.data.DataLoader:
        frames = TrainFrames(self.train_cache, self.model, self.cfg.data.augment, self._object_bank(),
                             self.cfg.data.min_points, self.cfg.data.sparse_boxes)
        workers = self.cfg.data.workers
        return torch.utils.data.DataLoader(frames, batch_sampler=self.sampler, collate_fn=Collator(self.model),
                                           num_workers=workers, worker_init_fn=seed_worker if workers else None,
                                           persistent_workers=False, prefetch_factor=2 if workers else None)

    def _object_bank(self) -> ObjectBank | None:
        """Ground-truth sampling's bank from the first training keyframes, when augment.gt_sampling is on."""
        cfg = self.cfg.data.augment.gt_sampling
        if not (self.cfg.data.augment.enabled and cfg.enabled):
            return None
        if self._bank is None:
            count = min(cfg.bank_frames, len(self.train_ds))
            self._bank = ObjectBank.collect((self.train_cache.frame(i, 1, boxes="crop").frame
                                             for i in range(count)), cfg)
            found = ", ".join(f"{n} {name}" for name, n in self._bank.counts().items()) or "no objects"
            _log(f"ground-truth sampling: {found} from {count} training keyframes", self.dist)
        return self._bank

    def _prewarm(self) -> None:
        if not self.cfg.data.prewarm or not self.dist.is_main:
            return
        jobs = [(self.train_cache, len(self.train_ds), scans_read(self.model, self.k_range[1]), "train"),
                (self.val_cache, min(self.cfg.eval.frames, len(self.val_ds)), 1 + self.val_ds.settings.num_past, "val")]
        for cache, count, scans, name in jobs:
            if not isinstance(cache, RenderCache):  # frames read from disk: nothing to render
                continue
            bar = _bar(count, f"render cache ({name}, {scans} scan{'s' if scans > 1 else ''} a frame)", self.progress)
            def advance(done: int, total: int, bar: Any = bar) -> None:
                bar.update(done - bar.n)

            cache.warm(range(count), scans, progress=advance, workers=os.cpu_count() or 1)
            bar.close()

    # -- the loop ---------------------------------------------------------------------------------
    def fit(self) -> dict[str, Any]:
        cfg = self.cfg
        if self.dist.distributed:
            import torch.distributed as tdist

            tdist.barrier()
        bar = _bar(cfg.steps, "train", self.progress, initial=self.step)
        self._start, last_eval, out_of_time = time.perf_counter(), None, False
        window = {"loss": 0.0, "n": 0, "data": 0.0, "compute": 0.0, "samples": 0}
        while self.step < cfg.steps:
            epoch, position = self._epoch_position()
            self.sampler.set_epoch(epoch)
            self.sampler.set_start(position)
            t_data = time.perf_counter()
            for batch in self._loader():
                t0 = time.perf_counter()
                window["data"] += t0 - t_data
                record = self._train_step(batch)
                if batch.skipped:
                    self.skipped_frames += len(batch.skipped)
                    _log(f"step {self.step + 1}: skipped unreadable frame(s) {', '.join(batch.skipped)} "
                         f"({self.skipped_frames} so far)", self.dist)
                t1 = time.perf_counter()
                window["compute"] += t1 - t0
                window["loss"] += record["loss"]
                window["n"] += 1
                window["samples"] += len(batch.frame_ids) * self.dist.world_size
                self.step += 1
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    busy = window["data"] + window["compute"]
                    record.update(step=self.step, epoch=epoch, kind="train",
                                  loss_mean=window["loss"] / window["n"],
                                  data_wait=window["data"] / busy if busy else 0.0,
                                  samples_per_s=window["samples"] / busy if busy else 0.0,
                                  step_s=busy / window["n"], elapsed_s=self._elapsed(),
                                  skipped_frames=self.skipped_frames)
                    bar.set_postfix(loss=f"{record['loss_mean']:.3f}", lr=f"{record['lr']:.2e}",
                                    sps=f"{record['samples_per_s']:.1f}")
                    self._record(record)
                    window = {"loss": 0.0, "n": 0, "data": 0.0, "compute": 0.0, "samples": 0}
                out_of_time = self._out_of_time()
                done = self.step >= cfg.steps or out_of_time
                if self.step % cfg.eval.every == 0 or done:
                    last_eval = self._evaluate()
                if self.step % cfg.checkpoint.every == 0 or done:
                    self._checkpoint()
                t_data = time.perf_counter()
                if done:
                    break
            if self.step < cfg.steps and out_of_time:
                _log(f"stopping at step {self.step}: max_minutes {cfg.max_minutes:g} reached", self.dist)
                break
        bar.close()
        if self.dist.is_main:
            save_weights(self.model, self.run_dir / "last.safetensors")
            self._plot()
        return {"step": self.step, "best": self.best, "eval": last_eval, "skipped_frames": self.skipped_frames}

    def _elapsed(self) -> float:
        """Seconds of training in the run so far: this process's and those before its resume."""
        return self.elapsed_before + time.perf_counter() - self._start

    def _out_of_time(self) -> bool:
        """Whether max_minutes has passed; under DDP rank 0's clock decides for every rank."""
        if self.cfg.max_minutes is None:
            return False
        late = time.perf_counter() - self._start > 60 * self.cfg.max_minutes
        if self.dist.distributed:
            import torch.distributed as tdist

            flag = torch.tensor([float(late)], device=self.device if self.device.type == "cuda" else "cpu")
            tdist.broadcast(flag, src=0)
            late = bool(flag.item())
        return late

    def _epoch_position(self) -> tuple[int, int]:
        """(epoch, batches done in it): every step consumes one batch, so the step says where the sampler is."""
        return divmod(self.step, max(len(self.sampler), 1))

    def _train_step(self, batch: Any) -> dict[str, Any]:
        cfg = self.cfg
        set_train_mode(self.model, self.frozen_bn)
        inputs, targets = inputs_to(batch.inputs, self.device), targets_to(batch.targets, self.device)
        with torch.autocast(self.device.type, enabled=cfg.amp and self.device.type == "cuda"):
            out = self.forward(inputs)
            terms = detection_loss(out.heads[-1], targets, cfg.loss, self.class_weights)
            aux = self.model.aux_loss(out)
            loss = terms.total + cfg.loss.aux_weight * aux
        if not torch.isfinite(loss):
            raise TrainError(f"step {self.step + 1}: the loss is {float(loss)} (frames {', '.join(batch.frame_ids)}); "
                             "lower optim.lr or check the data")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        grad_norm = None
        if cfg.optim.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.optim.grad_clip))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        lr = self.optimizer.param_groups[0]["lr"]
        self.scheduler.step()
        record = {"loss": float(loss.detach()), **{k: float(getattr(terms, k).detach()) for k in
                                                    ("cls", "loc", "size", "heading", "direction")},
                  "aux": float(aux.detach()),
                  "positives": terms.num_positive, "lr": lr, "k": batch.num_scans - 1, "grad_norm": grad_norm}
        if self.on_step is not None:
            self.on_step({**record, "step": self.step + 1})
        return record

    def _record(self, record: dict[str, Any]) -> None:
        if self.dist.is_main:
            _append_jsonl(self.metrics_file, record)

    def _evaluate(self) -> dict[str, Any] | None:
        if not self.dist.is_main:
            return None
        cfg = self.cfg.eval
        t0 = time.perf_counter()
        result = evaluate_model(self.model, self.val_cache, cfg.frames, cfg.score_floor, cfg.past_scans,
                                cfg.batch_size, self.device)
        record = {"kind": "eval", "step": self.step, "eval_s": time.perf_counter() - t0, **result}
        self._record(record)
        nds = result["NDS"]
        if nds > self.best["nds"]:
            self.best = {"nds": nds, "step": self.step, "mAP": result["mAP"]}
            save_weights(self.model, self.run_dir / "best.safetensors")
            write_text_atomic(self.run_dir / "best.json", json.dumps({**self.best, "metrics": result}, indent=2) + "\n")
        _log(f"step {self.step}: val NDS {nds:.3f} mAP {result['mAP']:.3f} (best NDS {self.best['nds']:.3f} at "
             f"step {self.best['step']})", self.dist)
        return result

    def _checkpoint(self) -> None:
        if not self.dist.is_main:
            return
        epoch, position = self._epoch_position()
        sampler = {**self.sampler.state_dict(consumed=0), "epoch": epoch, "position": position}
        state = {"step": self.step, "best": self.best, "sampler": sampler, "skipped_frames": self.skipped_frames,
                 "elapsed_s": self._elapsed(),
                 "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {}}
        save_checkpoint(self.run_dir, self.step, self.model, self.optimizer, self.scheduler, state,
                        keep_last=self.cfg.checkpoint.keep_last)

    def _plot(self) -> None:
        from .plots import plot_run

        msg = plot_run(self.metrics_file, self.run_dir / "loss_curve.png")
        if msg:
            _log(msg, self.dist)


def _bar(total: int, desc: str, enabled: bool, initial: int = 0) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, initial=initial, disable=not enabled, file=sys.stderr, dynamic_ncols=True,
                leave=True)
