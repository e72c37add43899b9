"""``train``: PPO training of het / hom / hom_index / dico teams on a sim_bridge scenario, SND every iteration.

    train --scenario NAME [--scenario-args YAML] --model het|hom|hom_index|dico
          [--snd-des X] [--snd-constraint eq|ge|le] [--frames N] [--frames-per-batch N] [--seed K]
          [--schedule "ITER:KEY=VALUE; ..."] [--out DIR] [--resume] [--publish]

Outputs in ``--out``: metrics.csv (one row per iteration, ``ppo.METRIC_COLUMNS``), config.json (every
setting, versions), policies/<agent id>.pt (TorchScript, the policy contract), checkpoint.pt (weights,
optimiser, counters, RNG state: tensors and numbers only, loaded with ``weights_only=True``),
snd_over_training.png, reward_over_training.png. Bad input exits 2 with one line before any work. Ctrl-C
(SIGINT, also when started in the background) or SIGTERM writes the checkpoint and policies of the last
complete iteration (exit 130).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import platform
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import asdict
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
import yaml
from tqdm import tqdm

from sim_bridge import SCENARIOS, make_env
from snd_monitor.learning.env import live_keys
from snd_monitor.learning.models import CONSTRAINTS, MODELS, export_agent
from snd_monitor.learning.plots import plot_training
from snd_monitor.learning.ppo import METRIC_COLUMNS, TrainConfig, Trainer

EXIT_USAGE = 2


class UsageError(ValueError):
    """Bad command-line input: reported as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one clear line, exit 2 (argparse prints the usage as well)
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``train`` (errors raise UsageError instead of exiting)."""
    p = _Parser(prog="train", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", required=True, help=f"one of {', '.join(sorted(SCENARIOS))}")
    p.add_argument("--scenario-args", default="", help="YAML mapping of scenario kwargs, e.g. '{n_agents: 4}'")
    p.add_argument("--model", required=True, help="het | hom | hom_index | dico")
    p.add_argument("--snd-des", type=float, default=None, help="dico: desired SND (>= 0, action units)")
    p.add_argument("--snd-constraint", default=None, help="dico: eq (default) | ge | le")
    p.add_argument("--frames", type=int, default=600_000, help="total env frames (default 600000)")
    p.add_argument("--frames-per-batch", type=int, default=6000, help="frames per iteration (default 6000)")
    p.add_argument("--num-envs", type=int, default=0, help="worlds per batch; 0 = frames-per-batch // max_steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--schedule", default="", help='"ITER:KEY=VALUE; ..." live scenario changes, e.g. '
                                                  '"0:wind=0; 100:wind=2"')
    p.add_argument("--hidden", default="64,64", help="hidden layer widths, comma separated (default 64,64)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--minibatch-size", type=int, default=1000)
    p.add_argument("--sgd-epochs", type=int, default=10)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lmbda", type=float, default=0.9)
    p.add_argument("--clip-epsilon", type=float, default=0.2)
    p.add_argument("--entropy-coef", type=float, default=0.0)
    p.add_argument("--tau", type=float, default=0.01, help="dico: EMA rate of the SND estimate")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--save-every", type=int, default=10, help="export policies and plots every k iterations")
    p.add_argument("--out", default="runs/train", help="output directory")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    p.add_argument("--publish", action="store_true", help="publish snd_msgs/SystemDiversity on /snd per iteration")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_schedule(text: str, scenario: str) -> list[tuple[int, str, float]]:
    """Parse ``"ITER:KEY=VALUE; ..."`` into sorted [(iteration, key, value)]; keys must be live in ``scenario``.

    Each value is checked by the scenario's setter on a probe world. Raises UsageError.
    """
    events = []
    keys = live_keys(scenario)
    probe = None
    for item in filter(None, (part.strip() for part in text.split(";"))):
        try:
            it_text, assignment = item.split(":", 1)
            key, value_text = assignment.split("=", 1)
            it, key, value = int(it_text), key.strip(), float(value_text)
        except ValueError:
            raise UsageError(f"--schedule entry {item!r} is not ITER:KEY=VALUE") from None
        if it < 0:
            raise UsageError(f"--schedule entry {item!r}: iteration must be >= 0")
        if key not in keys:
            raise UsageError(f"--schedule entry {item!r}: {key!r} cannot change live in {scenario} "
                             f"(live keys: {', '.join(keys) or 'none'})")
        probe = probe or make_env(scenario)
        try:
            getattr(probe, f"set_{key}")(value)
        except ValueError as err:
            raise UsageError(f"--schedule entry {item!r}: {err}") from None
        events.append((it, key, value))
    return sorted(events)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Validate every option (no training work) and build the TrainConfig; raises UsageError."""
    if args.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {args.scenario!r}; choose one of {', '.join(sorted(SCENARIOS))}")
    if args.model not in MODELS:
        raise UsageError(f"unknown model {args.model!r}; choose one of {', '.join(MODELS)}")
    try:
        kwargs = yaml.safe_load(args.scenario_args) if args.scenario_args.strip() else {}
    except yaml.YAMLError as err:
        raise UsageError(f"--scenario-args is not YAML: {str(err).splitlines()[0]}") from None
    if not isinstance(kwargs, dict):
        raise UsageError(f"--scenario-args must be a mapping such as '{{n_agents: 4}}', got {args.scenario_args!r}")
    if "seed" in kwargs:
        raise UsageError("--scenario-args must not set seed; use --seed")
    try:
        make_env(args.scenario, **kwargs)
    except ValueError as err:
        raise UsageError(str(err).splitlines()[0]) from None
    if args.model == "dico":
        if args.snd_des is None:
            raise UsageError("--model dico needs --snd-des X (X >= 0)")
        if not (math.isfinite(args.snd_des) and args.snd_des >= 0):
            raise UsageError(f"--snd-des must be a finite value >= 0, got {args.snd_des}")
        if args.snd_constraint is not None and args.snd_constraint not in CONSTRAINTS:
            raise UsageError(f"--snd-constraint must be one of {', '.join(CONSTRAINTS)}, got {args.snd_constraint!r}")
        if not 0 < args.tau <= 1:
            raise UsageError(f"--tau must be in (0, 1], got {args.tau}")
    else:
        if args.snd_constraint is not None:
            raise UsageError("--snd-constraint applies to --model dico only")
        if args.snd_des is not None:
            raise UsageError("--snd-des applies to --model dico only")
    for name in ("frames", "frames_per_batch", "minibatch_size", "sgd_epochs", "threads", "save_every"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_envs < 0:
        raise UsageError(f"--num-envs must be >= 0, got {args.num_envs}")
    for name in ("lr", "gamma", "lmbda", "clip_epsilon"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if not (math.isfinite(args.entropy_coef) and args.entropy_coef >= 0):
        raise UsageError(f"--entropy-coef must be >= 0, got {args.entropy_coef}")
    try:
        hidden = [int(x) for x in args.hidden.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--hidden must be comma-separated integers, got {args.hidden!r}") from None
    if not hidden or min(hidden) < 1:
        raise UsageError(f"--hidden must list widths >= 1, got {args.hidden!r}")
    schedule = parse_schedule(args.schedule, args.scenario)
    return TrainConfig(scenario=args.scenario, model=args.model, scenario_args=kwargs,
                       snd_des=args.snd_des if args.model == "dico" else None,
                       snd_constraint=(args.snd_constraint or "eq") if args.model == "dico" else None,
                       frames=args.frames, frames_per_batch=args.frames_per_batch, num_envs=args.num_envs,
                       seed=args.seed, schedule=schedule, hidden=hidden, lr=args.lr,
                       minibatch_size=args.minibatch_size, sgd_epochs=args.sgd_epochs, clip_epsilon=args.clip_epsilon,
                       gamma=args.gamma, lmbda=args.lmbda, entropy_coef=args.entropy_coef, tau=args.tau,
                       threads=args.threads)


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("torch", "torchrl", "tensordict", "numpy", "pymunk", "pettingzoo"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _comparable(config: dict[str, Any]) -> dict[str, Any]:
    """config.json settings that must match on --resume (all but the frame budget), JSON-normalised."""
    return {k: v for k, v in json.loads(json.dumps(config)).items() if k != "frames"}


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class Run:
    """The output directory of one training run: metrics.csv, config.json, checkpoint, policies, plots."""

    def __init__(self, out: Path, trainer: Trainer, extra: dict[str, Any]):
        self.out, self.trainer = out, trainer
        self.extra = extra
        self.rows: list[dict[str, Any]] = []

    @property
    def metrics_path(self) -> Path:
        """Path of metrics.csv."""
        return self.out / "metrics.csv"

    def start(self, resume: bool) -> None:
        """Create the folder, restore the checkpoint and earlier rows on resume, write config.json and the header."""
        self.out.mkdir(parents=True, exist_ok=True)
        cfg = asdict(self.trainer.config)
        if resume:
            state = torch.load(self.out / "checkpoint.pt", weights_only=True)
            self.trainer.load_state_dict(state)
            with open(self.metrics_path, newline="") as fh:
                self.rows = [r for r in csv.DictReader(fh) if int(r["iteration"]) < self.trainer.iteration]
        config = dict(cfg, **self.extra, versions=_versions())
        (self.out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        with open(self.metrics_path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=METRIC_COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)

    def append(self, metrics: dict[str, Any]) -> None:
        """Append one iteration's row to metrics.csv (floats at full precision, NaN as blank)."""
        row = {k: _fmt(metrics[k]) for k in METRIC_COLUMNS}
        self.rows.append(row)
        with open(self.metrics_path, "a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=METRIC_COLUMNS).writerow(row)

    def save(self, state: dict[str, Any], actor_state: dict[str, Any] | None = None,
             policies: bool = True) -> None:
        """Write checkpoint.pt from ``state``; with ``policies`` also the TorchScript files and the plots."""
        _atomic_save(state, self.out / "checkpoint.pt")
        if not policies:
            return
        actor = self.trainer.actor
        if actor_state is not None:
            actor.load_state_dict(actor_state)
        pol = self.out / "policies"
        pol.mkdir(exist_ok=True)
        for i, agent in enumerate(self.extra["agent_ids"]):
            tmp = pol / f"{agent}.pt.tmp"
            torch.jit.save(export_agent(actor, i), str(tmp))
            os.replace(tmp, pol / f"{agent}.pt")
        self.plot()

    def plot(self) -> None:
        """Write the two training figures."""
        plot_training(self.rows, self.trainer.config.schedule, self.out)


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


@contextlib.contextmanager
def _deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT/SIGTERM until the block ends, then raise KeyboardInterrupt (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: pending.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if pending:
        raise KeyboardInterrupt(signal.Signals(pending[0]).name)


def train(config: TrainConfig, out: Path, resume: bool = False, publish: bool = False, progress: bool = True,
          save_every: int = 10) -> Path:
    """Run (or continue) training into ``out``; returns ``out``. KeyboardInterrupt is saved, then re-raised."""
    torch.set_num_threads(config.threads)
    trainer = Trainer(config)
    extra: dict[str, Any] = {"agent_ids": list(trainer.env.agent_ids), "obs_dim": trainer.obs_dim,
             "action_dim": trainer.action_dim, "num_envs_resolved": trainer.num_envs,
             "steps_per_iteration": trainer.steps_per_iteration,
             "frames_per_iteration": trainer.frames_per_iteration,
             "iterations": max(1, config.frames // trainer.frames_per_iteration),
             "algorithm": "MAPPO (ClipPPOLoss, GAE, centralised critic)"}
    run = Run(out, trainer, extra)
    run.start(resume)
    publisher = None
    if publish:
        from snd_monitor.learning.publish import SndPublisher

        publisher = SndPublisher(extra["agent_ids"])
    total = extra["iterations"]
    bar = tqdm(total=total * trainer.frames_per_iteration, initial=trainer.frames, unit="frame",
               disable=not progress, dynamic_ncols=True, file=sys.stderr)
    last = trainer.state_dict()
    try:
        while trainer.iteration < total:
            metrics = trainer.iterate()
            with _deferred_interrupts():  # the row, the checkpoint and `last` always describe one iteration
                run.append(metrics)
                last = trainer.state_dict()
                periodic = trainer.iteration % save_every == 0 or trainer.iteration == total
                run.save(last, policies=periodic)
            if publisher is not None:
                publisher.publish(metrics, trainer.steps_per_iteration)
            bar.update(trainer.frames_per_iteration)
            bar.set_postfix_str(f"{metrics['fps']:.0f} fps reward {metrics['reward']:.3g} "
                                f"snd {metrics['snd']:.3g}", refresh=False)
    except KeyboardInterrupt:
        run.save(last, actor_state=last["actor"])
        raise
    finally:
        bar.close()
        if publisher is not None:
            publisher.close()
    return out


def _interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``train``; returns the exit code (0, 2 for bad input, 130 when interrupted)."""
    # SIGTERM stops like Ctrl-C, and SIGINT works even when a shell started us in the background (it ignores
    # SIGINT for `cmd &`): both save the last complete iteration. The previous handlers are restored after.
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _main(argv)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _main(argv: list[str] | None) -> int:
    args_list = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser().parse_args(args_list)
        config = config_from_args(args)
        out = Path(args.out)
        if args.resume:
            if not (out / "checkpoint.pt").is_file() or not (out / "config.json").is_file():
                raise UsageError(f"--resume: no checkpoint.pt and config.json in {out}")
            saved = json.loads((out / "config.json").read_text())
            now = _comparable(asdict(config))
            diff = sorted(k for k in now if saved.get(k) != now[k])
            if diff:
                raise UsageError(f"--resume: settings differ from {out}/config.json: {', '.join(diff)}")
        elif (out / "checkpoint.pt").exists():
            raise UsageError(f"{out} already holds a run (checkpoint.pt); pass --resume or another --out")
    except UsageError as err:
        print(f"train: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    try:
        train(config, out, resume=args.resume, publish=args.publish, progress=not args.no_progress,
              save_every=args.save_every)
    except KeyboardInterrupt:
        print(f"train: interrupted; checkpoint and policies of the last complete iteration are in {out}",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
