"""The training run: stages of micro-steps with checkpoints, resume, guard rails, logging and validation.

A run's workdir holds everything it needs to continue, with the weights it started from: `checkpoints/` (the
trained part of the train state, the data position, the frozen weights' fingerprint),
`model_config.json` (the model being trained), `config.json` (the resolved settings), `metrics.jsonl` and
`tensorboard/`. Starting the same command again resumes from the latest complete checkpoint; at the end the model
is exported to `model/`, loadable with `load_unipr3d` and `eval.py`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time

import jax
import numpy as np
from flax import traverse_util
from jax.experimental import multihost_utils
from tqdm import tqdm

from unipr3d_jax import compile_cache
from unipr3d_jax.config import RUNTIME_FIELDS, UniPR3DConfig
from unipr3d_jax.data.registry import load_dataset
from unipr3d_jax.evaluation import evaluate_places
from unipr3d_jax.inference import Describer
from unipr3d_jax.locations import location, remove_tree
from unipr3d_jax.model import UniPR3D, init_unipr3d
from unipr3d_jax.sharding import abstract_on_mesh, global_batch, initialize_distributed, make_mesh, put_on_mesh
from unipr3d_jax.training import mining
from unipr3d_jax.training.checkpoints import (CheckpointReadError, FrozenWeightsChanged, StopRequest,
                                              TrainCheckpoints, fingerprint)
from unipr3d_jax.training.data import TrainingData
from unipr3d_jax.training.metrics_log import MetricsLog
from unipr3d_jax.training.model_init import initial_model
from unipr3d_jax.training.optimizer import (learning_rate_schedule, make_optimizer, merge_variables, split_variables,
                                            trainable_paths)
from unipr3d_jax.training.settings import ConfigError, check_config, model_from_section
from unipr3d_jax.training.workdir import WorkdirLock, check_resumed_config
from unipr3d_jax.training.step import TrainState, compile_train_step, loss_function, new_state
from unipr3d_jax.weights.model_dir import config_from_json, config_to_json, write_model_dir

_log = logging.getLogger(__name__)
MODEL_CONFIG_FILE = "model_config.json"
INTERRUPTED, FINISHED = "interrupted", "finished"


class TrainingDiverged(RuntimeError):
    pass


class TrainingCheckpointsDamaged(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class Stage:
    index: int
    name: str
    start: int  # first micro-step
    end: int  # one past the last
    trainable: tuple[str, ...]


def plan_stages(config, steps_per_epoch: int) -> list[Stage]:
    stages, start = [], 0
    for i, s in enumerate(config.stages):
        end = start + round(s["epochs"] * steps_per_epoch)
        stages.append(Stage(i, s["name"], start, end, tuple(s["trainable"])))
        start = end
    return stages


def stage_producing(stages: list[Stage], step: int) -> Stage:
    """The stage whose optimiser state a checkpoint at `step` holds (the one that ran step - 1)."""
    return next((s for s in stages if s.start <= max(step - 1, 0) < s.end), stages[-1])


def stage_optimizer(config, stage: Stage, steps_per_epoch: int):
    """(the optimiser of a stage, its learning-rate schedule per update)."""
    o = config.optimizer.copy_and_resolve_references()
    o.total_steps = o.total_steps or -(-(stage.end - stage.start) // config.grad_accumulation)
    schedule = learning_rate_schedule(o, max(1, round(steps_per_epoch / config.grad_accumulation)))
    return make_optimizer(o, schedule, config.grad_accumulation), schedule


def abstract_state(mesh, model_config: UniPR3DConfig, optimizer, stage: Stage) -> tuple[TrainState, frozenset]:
    """(the shapes, dtypes and shardings of a train state of `stage` on `mesh`, without computing it; the paths of
    the variables it trains)."""
    variables = jax.eval_shape(lambda: init_unipr3d(model_config, jax.random.PRNGKey(0))[1])
    paths = trainable_paths(variables, stage.trainable)
    like = jax.eval_shape(lambda: new_state(variables, optimizer, paths, 0))
    return abstract_on_mesh(mesh, like), paths


def layout_changes(stored: UniPR3DConfig, new: UniPR3DConfig) -> list[str]:
    """The model settings ("model.backbone.scan_layers True (checkpoints: False)") in which `new` differs from
    `stored` when their variables differ in paths or shapes; none when only how the model computes differs."""
    def shapes(model_config):
        variables = jax.eval_shape(lambda: init_unipr3d(model_config, jax.random.PRNGKey(0))[1])
        return jax.tree.map(lambda leaf: leaf.shape, variables)

    old_flat, new_flat = (traverse_util.flatten_dict(c.to_dict(), sep=".") for c in (stored, new))
    differ = sorted(k for k in old_flat if old_flat[k] != new_flat[k] and k.split(".")[-1] not in RUNTIME_FIELDS)
    if not differ or shapes(stored) == shapes(new):
        return []
    return [f"model.{k} {new_flat[k]!r} (checkpoints: {old_flat[k]!r})" for k in differ]


class PendingMetrics:
    """The metrics of the steps dispatched since the last sync step, still on the devices, and the window's wall
    time; `flush` fetches them in one transfer and hands each step's to a callback in order."""

    def __init__(self, schedule):
        self._schedule = schedule
        self._steps: list[tuple[int, dict]] = []
        self.restart_clock()

    def restart_clock(self) -> None:
        self._started = time.perf_counter()

    def add(self, step: int, metrics: dict) -> None:
        self._steps.append((step, metrics))

    def flush(self, record) -> None:
        """record(step, metrics as numpy, learning rate of the next update, seconds per step) for each step."""
        if not self._steps:
            return
        fetched = jax.device_get([metrics for _, metrics in self._steps])
        seconds = (time.perf_counter() - self._started) / len(self._steps)
        for (step, _), metrics in zip(self._steps, fetched):
            record(step, metrics, float(jax.device_get(self._schedule(int(metrics["optimizer_step"])))), seconds)
        self._steps.clear()


class Run:
    """One training run in a workdir (fresh or resumed)."""

    def __init__(self, config):
        initialize_distributed(config.distributed)
        check_config(config)
        compile_cache.enable(config.compile_cache, "config.compile_cache")
        self.config = config
        self.workdir = location(config.workdir, "config.workdir")
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.lock = WorkdirLock(self.workdir)
        if jax.process_index() == 0:  # the processes of one run share the workdir; the lock keeps other runs out
            self.lock.acquire()
        self.checkpoints = TrainCheckpoints(self.workdir / "checkpoints", config.checkpoint.every_steps,
                                            config.checkpoint.keep)
        try:  # before the data and the weights are read
            self._check_resumable()
        except BaseException:
            self.checkpoints.close()
            self.lock.release()
            raise
        self.mesh = make_mesh(config.mesh.model, jax.devices()[:config.mesh.devices or None])
        self.data = TrainingData(config.data, config.batch_size, config.seed)
        self.stages = plan_stages(config, self.data.steps_per_epoch)
        self.total_steps = self.stages[-1].end if not config.max_steps else min(config.max_steps,
                                                                                self.stages[-1].end)
        self.log = MetricsLog(self.workdir)
        self._postfix: dict = {}  # the progress bar's numbers, from the last step fetched
        self.validation = load_dataset(config.validation.dataset, config.validation.data_root,
                                       config.validation.sequence_length) if config.validation.dataset else None
        if jax.process_index() == 0:
            (self.workdir / "config.json").write_text(config.to_json_best_effort(indent=2) + "\n")

    def _check_resumable(self) -> None:
        """A workdir whose checkpoints were all set aside is not trained again from step 0 in silence; a resume keeps
        the stored settings (or says so) and the parameter layout of its checkpoints."""
        directory = self.workdir / "checkpoints"
        if self.checkpoints.latest_step() is None:
            set_aside = sorted(p.name for p in directory.glob("*.damaged"))
            if set_aside:
                raise ConfigError(f"config.workdir: {directory} holds no readable checkpoint, only the unreadable ones "
                                  f"set aside as {', '.join(set_aside)}; starting again would train from step 0: "
                                  "move them away to do so, or train in a new workdir")
            return
        check_resumed_config(self.workdir / "config.json", self.config)
        differ = layout_changes(config_from_json(self.workdir / MODEL_CONFIG_FILE), model_from_section(self.config))
        if differ:
            raise ConfigError(f"config.model: the checkpoints in {directory} hold the parameters of another layout: "
                              f"{', '.join(differ)}; set it back to resume this workdir (its checkpoints are left as "
                              "they are), or train in a new workdir")

    # --- state -------------------------------------------------------------------------------------------------
    def _optimizer(self, stage: Stage):
        return stage_optimizer(self.config, stage, self.data.steps_per_epoch)

    def _start(self):
        """(model config, state, data position) from the latest checkpoint, or fresh."""
        if self.checkpoints.latest_step() is not None:
            return self._restore_newest_readable()
        model_config, variables = self._initial_model()
        if jax.process_index() == 0:
            (self.workdir / MODEL_CONFIG_FILE).write_text(config_to_json(model_config) + "\n")
        stage = self.stages[0]
        optimizer, _ = self._optimizer(stage)
        paths = trainable_paths(variables, stage.trainable)
        state = put_on_mesh(self.mesh, new_state(variables, optimizer, paths, self.config.seed))
        return model_config, state, {"epoch": 0, "iterator": None, "mined": None}

    def _initial_model(self) -> tuple[UniPR3DConfig, dict]:
        """The model config and variables the run starts from (a resume starts from them too: its checkpoints hold
        only what the stages train), with the fingerprint of their frozen part kept for the checkpoints."""
        model_config, variables = initial_model(self.config, jax.random.PRNGKey(self.config.seed + 1))
        self._trained = frozenset().union(*(trainable_paths(variables, s.trainable) for s in self.stages))
        _, frozen = split_variables(variables, self._trained)
        self._frozen_fingerprint = fingerprint(frozen)
        return model_config, variables

    def _save(self, step: int, state: TrainState, position: dict, force: bool = False) -> None:
        trained, _ = split_variables(state.variables, self._trained)
        self.checkpoints.save(step, state.replace(variables=trained), position, self._frozen_fingerprint, force=force)

    def _restore_newest_readable(self):
        """The newest checkpoint that reads back whole; a damaged one is reported in one line, set aside, and the one
        before it tried."""
        steps = self.checkpoints.all_steps()
        _, variables = self._initial_model()  # read once for every checkpoint tried
        for step in reversed(steps):
            try:
                return self.restore(step, variables)
            except CheckpointReadError as error:
                kept = self.checkpoints.set_aside(step)
                _log.warning("%s; kept as %s, trying the previous one", error, kept)
        raise TrainingCheckpointsDamaged(f"{self.workdir / 'checkpoints'}: none of the checkpoints {steps} can be "
                                         "read; move the directory away to start again")

    def restore(self, step: int, variables: dict | None = None):
        """(model config, state, data position) of this run's checkpoint at `step`, on the frozen weights the run
        starts from (`variables`, read again when not given), which must be those it was trained on."""
        model_config = config_from_json(self.workdir / MODEL_CONFIG_FILE)
        if variables is None:
            _, variables = self._initial_model()
        stage = stage_producing(self.stages, step)
        optimizer, _ = self._optimizer(stage)
        like, _ = abstract_state(self.mesh, model_config, optimizer, stage)
        saved, position, recorded = self.checkpoints.restore(
            step, like.replace(variables=split_variables(like.variables, self._trained)[0]))
        if recorded != self._frozen_fingerprint:
            raise FrozenWeightsChanged(
                f"checkpoint {step} in {self.workdir / 'checkpoints'} was trained on other frozen weights (sha256 "
                f"{recorded[:16]}...) than the run starts from now ({self._frozen_fingerprint[:16]}..., from "
                f"config.init.backbone={self.config.init.backbone!r}, config.init.heads={self.config.init.heads!r} "
                "and the seed): put back the weights it started from, or train in a new workdir")
        _, frozen = split_variables(variables, self._trained)
        state = saved.replace(variables=merge_variables(saved.variables, put_on_mesh(self.mesh, frozen)))
        _log.warning("resumed from %s at step %d", self.workdir / "checkpoints", step)
        return model_config, state, position

    def _enter_stage(self, state: TrainState, stage: Stage, model, step: int):
        optimizer, schedule = self._optimizer(stage)
        paths = trainable_paths(state.variables, stage.trainable)
        if step == stage.start and stage.index > 0:  # a new stage: fresh optimiser for its variables
            trainable, _ = split_variables(state.variables, paths)
            state = put_on_mesh(self.mesh, state.replace(opt_state=jax.jit(optimizer.init)(trainable)))
        loss_fn = loss_function(self.config.loss, self.config.data.num_positives)
        step_fn = compile_train_step(self.mesh, state, model=model, loss_fn=loss_fn, optimizer=optimizer, paths=paths)
        return state, step_fn, schedule

    # --- loop --------------------------------------------------------------------------------------------------
    def run(self) -> dict:
        """The steps run without waiting for the devices: their metrics stay there until a sync step (logging,
        checkpoint, validation, stop, the last step) fetches them all, and the next batch goes to the devices while a
        step runs."""
        model_config, state, position = self._start()
        model = UniPR3D(model_config)
        step = int(state.step)
        stop = StopRequest(every=self.config.log_every_steps)
        stage = next((s for s in self.stages if s.start <= step < s.end), self.stages[-1])
        state, step_fn, schedule = self._enter_stage(state, stage, model, step)
        iterator, position = self._epoch_iterator(position, model, state)
        bar = tqdm(total=self.total_steps, initial=step, desc="train", unit="step",
                   disable=jax.process_index() != 0)
        window = PendingMetrics(schedule)
        status = FINISHED
        try:
            if step < self.total_steps:
                batch, iterator, position = self._next_batch(iterator, position, model, state)
            while step < self.total_steps:
                if step == stage.end:
                    window.flush(self._record)
                    stage = self.stages[stage.index + 1]
                    state, step_fn, schedule = self._enter_stage(state, stage, model, step)
                    window = PendingMetrics(schedule)
                state, metrics = step_fn(state, batch)
                step += 1
                window.add(step, metrics)
                bar.update(1)
                stopping = stop.requested(step)
                if stopping or self._sync_due(step):
                    window.flush(self._record)  # before any checkpoint: none is saved past a diverged step
                    bar.set_postfix(self._postfix)
                    self._save(step, state, position, force=stopping)
                    if self._validation_due(step):
                        self._validate(model, state, step)
                    window.restart_clock()  # a window's time is its steps', not the saves' or the validations'
                if stopping:
                    status = INTERRUPTED
                    break
                if step < self.total_steps:  # to the devices while the step runs
                    batch, iterator, position = self._next_batch(iterator, position, model, state)
            else:
                self._save(step, state, position, force=True)
            self.checkpoints.wait()
        finally:
            bar.close()
            stop.restore_handlers()
        if status == FINISHED:
            self._validate(model, state, step)
            self._export(model_config, state)
        return {"status": status, "step": step, "skipped": int(state.skipped), "state": state, "model": model}

    def _sync_due(self, step: int) -> bool:
        return (step % self.config.log_every_steps == 0 or step == self.total_steps
                or self.checkpoints.due(step) or self._validation_due(step))

    def _record(self, step: int, metrics: dict, lr: float, seconds: float) -> None:
        """One fetched step: the divergence guard, and the metrics log every log_every_steps."""
        self._guard(metrics, step)
        images_per_second = self.data.images_per_step(self.config.batch_size) / seconds
        self._postfix = dict(loss=f"{float(metrics['loss']):.4f}", lr=f"{lr:.2e}", s=f"{seconds:.2f}",
                             img_s=f"{images_per_second:.1f}")
        if step % self.config.log_every_steps == 0 or step == self.total_steps:
            self.log.write(step, "train", dict(
                loss=metrics["loss"], lr=lr, grad_norm=metrics["grad_norm"], step_seconds=seconds,
                images_per_second=images_per_second,
                **{k: v for k, v in metrics.items() if k not in ("loss", "grad_norm", "finite", "bad_streak")}))

    def _epoch_iterator(self, position: dict, model, state):
        mined = position.get("mined")
        if mined is None and self.config.mining.cached and position["iterator"] is None:
            mined = self._mine(model, state, position["epoch"])
        iterator = self.data.epoch(position["epoch"], None if mined is None else np.asarray(mined))
        if position["iterator"] is not None:
            iterator.set_state(position["iterator"])
        return iterator, dict(position, mined=mined)

    def _next_batch(self, iterator, position, model, state):
        """(the next batch on the devices, the iterator, the data position after it), into the next epoch at the
        end of one."""
        batch = next(iterator, None)
        if batch is None:
            position = {"epoch": position["epoch"] + 1, "iterator": None, "mined": None}
            iterator, position = self._epoch_iterator(position, model, state)
            batch = next(iterator, None)
            if batch is None:
                raise self.data.no_batch()
        return global_batch(self.mesh, batch), iterator, dict(position, iterator=iterator.get_state())

    def _mine(self, model, state, epoch: int) -> list:
        c = self.config
        mined = mining.mine_negatives(model, state.variables, self.mesh, self.data.train_set,
                                      self.data.size_hw, c.data.num_negatives, c.mining.pool_size,
                                      c.mining.batch_size, c.seed, epoch)
        return mined.tolist()

    def _guard(self, metrics: dict, step: int) -> None:
        if bool(metrics["finite"]):
            return
        streak = int(metrics["bad_streak"])
        _log.warning("step %d: non-finite loss or gradients (loss=%s); update skipped (%d in a row, %d in all)",
                     step, metrics["loss"], streak, int(metrics["skipped"]))
        if streak > self.config.max_bad_steps:
            self.checkpoints.wait()
            last = self.checkpoints.latest_step()
            kept = "no checkpoint was written" if last is None else f"the last checkpoint ({last}) is intact"
            raise TrainingDiverged(
                f"{streak} consecutive micro-batches had a non-finite loss or gradients (more than "
                f"max_bad_steps={self.config.max_bad_steps}); stopped at step {step} without saving, and {kept}: "
                "lower optimizer.learning_rate, try model.backbone.compute_dtype='float32', or check the data")

    def _validation_due(self, step: int) -> bool:
        every = self.config.validation.every_steps or self.data.steps_per_epoch  # 0: every epoch
        return self.validation is not None and step < self.total_steps and step % every == 0

    def _validate(self, model, state: TrainState, step: int) -> None:
        if self.validation is None:
            return
        v = self.config.validation
        describer = Describer(model, state.variables, self.mesh, v.batch_size)
        outcome = evaluate_places(describer, self.validation, tuple(self.config.data.image_size), tuple(v.ks))
        if outcome is None:  # every process describes; process 0 searches and logs
            return
        metrics = outcome["metrics"]
        recalls = {k: val for k, val in metrics.items() if k.startswith("R@")}
        self.log.write(step, f"val/{self.validation.name}", recalls)
        tqdm.write(f"step {step} {self.validation.name}: " + ", ".join(f"{k} {val:.1f}" for k, val in recalls.items()))

    def close(self) -> None:
        self.checkpoints.close()
        self.log.close()
        self.lock.release()

    def _export(self, model_config: UniPR3DConfig, state: TrainState) -> None:
        variables = jax.device_get(state.variables) if jax.process_count() == 1 else (
            multihost_utils.process_allgather(state.variables, tiled=True))  # every process takes part
        if jax.process_index() != 0:
            return
        target = self.workdir / "model"
        remove_tree(target)
        provenance = {"trained_by": "unipr3d_jax train.py", "step": int(state.step), "workdir": str(self.workdir)}
        write_model_dir(target, model_config, variables, provenance)


def train(config) -> dict:
    run = Run(config)
    try:
        result = run.run()
    except BaseException:
        with contextlib.suppress(OSError):  # a full disk fails the logs' last flush too: report the first failure
            run.close()
        raise
    run.close()
    return result


