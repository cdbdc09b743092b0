"""What train.py, play.py and benchmark.py share: argument parsing, checkpoints, runs, errors.

Arguments are ``key=value`` words. Each script names the keys it owns; any other key is a
config override, applied strictly (``dexloco.config``): env keys as they are
(``rewards.collision.weight=-2``), train keys under ``train.`` (``train.algorithm.learning_rate=3e-4``).
Bad input ends the script with one line ``error: …`` on stderr and exit status 2, before
anything is written.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dexloco import registry
from dexloco.config import ConfigError, apply_overrides, from_dict, to_dict

CHECKPOINT_FORMAT = "dexloco-checkpoint-1"
PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
_UMASK = os.umask(0)  # read once, at import: umask can only be read by setting it
os.umask(_UMASK)


class UsageError(Exception):
    """Bad input from the command line: reported in one line, exit status 2."""


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A Markdown table, one line per row, each cell as given."""
    lines = [header, ["---"] * len(header), *rows]
    return "".join("| " + " | ".join(str(cell) for cell in line) + " |\n" for line in lines)


HELP_WORDS = ("-h", "--help", "help")
OVERRIDES_HELP = """Any other key=value word overrides a config field, strictly: env fields as they are
(rewards.collision.weight=-2, sim.backend=mujoco), runner / PPO / network fields under train.
(train.algorithm.learning_rate=3e-4). cfg/base.py holds every field and its default, cfg/tasks.py
each task's own values, and a run's config.json the values it ran with."""


def run_main(main: Callable[[list[str]], int]) -> None:
    """Run ``main(argv)``; turn the expected failures into one line and a non-zero exit (with
    ``DEXLOCO_TRACEBACK=1`` in the environment, the traceback instead).

    ``-h``, ``--help`` or ``help`` anywhere prints the calling script's usage (its docstring)."""
    argv = sys.argv[1:]
    if any(word in HELP_WORDS for word in argv):
        print((sys.modules[main.__module__].__doc__ or "").strip() + "\n\n" + OVERRIDES_HELP)
        sys.exit(0)
    try:
        sys.exit(main(argv))
    except (UsageError, ConfigError, registry.UnknownTaskError, FileNotFoundError) as exc:
        if os.environ.get("DEXLOCO_TRACEBACK"):  # for a developer who wants to see where it was raised
            raise
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


def parse_kv(argv: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for word in argv:
        key, sep, value = word.partition("=")
        if not sep or not key:
            raise UsageError(f"arguments are key=value words; got {word!r}")
        if key in out and key != "checkpoint":
            raise UsageError(f"argument {key!r} given twice")
        out[key] = value
    return out


def split_overrides(args: dict[str, str], owned: set[str]) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """(script's own keys, env overrides, train overrides)."""
    own = {k: v for k, v in args.items() if k in owned}
    env = {k: v for k, v in args.items() if k not in owned and not k.startswith("train.")}
    train = {k[len("train."):]: v for k, v in args.items() if k.startswith("train.")}
    return own, env, train


def pick_device(requested: str | None) -> str:
    if requested:
        dev = requested
        if dev.startswith("cuda") and not torch.cuda.is_available():
            raise UsageError(f"device={dev} asked for, but no CUDA device is available")
        if not (dev == "cpu" or dev.startswith("cuda")):
            raise UsageError(f"device must be cpu, cuda or cuda:N; got {dev!r}")
        return dev
    return "cuda" if torch.cuda.is_available() else "cpu"


def parse_int(name: str, value: str, minimum: int | None = None) -> int:
    try:
        out = int(value)
    except ValueError:
        raise UsageError(f"{name} must be an integer, got {value!r}") from None
    if minimum is not None and out < minimum:
        raise UsageError(f"{name} must be >= {minimum}, got {out}")
    return out


def parse_bool(name: str, value: str) -> bool:
    if value.lower() not in ("true", "false"):
        raise UsageError(f"{name} must be true or false, got {value!r}")
    return value.lower() == "true"


def parse_size(name: str, value: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` in pixels, e.g. 640x480."""
    w, sep, h = value.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) >= 16 and int(h) >= 16):
        raise UsageError(f"{name} must be WIDTHxHEIGHT in pixels, each at least 16, e.g. 640x480; got {value!r}")
    return int(w), int(h)


def check_writable(path: Path, name: str, folder: bool = False) -> None:
    """Stop now, in one line, where writing ``path`` (a file; with ``folder``, a folder to create)
    would fail only after minutes of training or rollouts: the nearest folder that exists on its
    way must be one this process may write in."""
    if not folder and path.is_dir():
        raise UsageError(f"{name}: {path} is a folder; name a file")
    where = path.parent
    while not where.exists():
        where = where.parent
    if not where.is_dir():
        raise UsageError(f"{name}: cannot write {path}: {where} is a file, not a folder")
    if not os.access(where, os.W_OK | os.X_OK):
        raise UsageError(f"{name}: cannot write {path}: no permission to write in {where}")


def _replace_atomically(path: Path, write: Callable[[str], None]) -> None:
    """Write ``path`` through ``write(tmp)`` on a temporary file beside it, then rename that over
    it: readers see the old file or the whole new one, never a torn one. The file gets the usual
    permissions (0666 less the umask), not mkstemp's owner-only 0600, so that a lab's shared
    logs stay readable as torch.save's would be."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write a file so that readers see the old one or the whole new one, never a torn one."""
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    _replace_atomically(path, write)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def write_rows(out: Path, rows: list[dict], markdown: Callable[[list[dict]], str]) -> None:
    """``rows`` as JSON at ``out`` and as ``markdown``'s table beside it (``.md``), each atomically."""
    atomic_write_json(out, rows)
    atomic_write_bytes(out.with_suffix(".md"), markdown(rows).encode())


def print_rows(out: Path | None, rows: list[dict], markdown: Callable[[list[dict]], str]) -> None:
    """The measuring tools' last words: the table, and where ``write_rows`` put it."""
    print(markdown(rows))
    if out:
        print(f"wrote {out} and {out.with_suffix('.md')}")


def announce(k: int, total: int, started: float, what: str) -> None:
    """The progress line of item ``k`` (from 0) of ``total`` in a long measuring loop, on stderr:
    ``[k+1/total] what (S s so far, ETA E s) ...``, the ETA from the mean time of the items done."""
    elapsed = time.perf_counter() - started
    eta = "" if k == 0 else f", ETA {elapsed / k * (total - k):.0f} s"
    print(f"[{k + 1}/{total}] {what} ({elapsed:.0f} s so far{eta}) ...", file=sys.stderr, flush=True)


def atomic_torch_save(obj: Any, path: Path) -> None:
    _replace_atomically(path, lambda tmp: torch.save(obj, tmp))


@dataclass
class RunConfig:
    """Everything needed to rebuild a run's env and policy: written beside every checkpoint."""

    task: str
    env: Any  # ConfinedEnvCfg
    train: Any  # TrainCfg
    world_size: int = 1
    command: str = ""

    def to_json(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "task": self.task, "world_size": self.world_size,
                "command": self.command, "env": to_dict(self.env), "train": to_dict(self.train)}

    @staticmethod
    def from_json(data: dict, source: str) -> RunConfig:
        if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
            raise UsageError(f"{source} holds no dexloco run config")
        spec = registry.get(data["task"])
        env = from_dict(type(spec.env_cfg()), data["env"])
        train = from_dict(type(spec.train_cfg()), data["train"])
        return RunConfig(data["task"], env, train, int(data.get("world_size", 1)), data.get("command", ""))


def latest_model(folder: Path) -> Path | None:
    """The highest-numbered ``model_<it>.pt`` in ``folder``, None if there is none. By pattern, so
    that ``model_best.pt`` or a half-written ``model_300.pt.tmp`` is never taken for it."""
    found = [p for p in folder.glob("model_*.pt") if p.stem.removeprefix("model_").isdigit()]
    return max(found, key=lambda p: int(p.stem.removeprefix("model_")), default=None)


def resolve_checkpoint(path: str) -> Path:
    """The checkpoint file ``path`` names: the file itself, or for a run directory its latest
    ``model_<it>.pt`` (as legged_gym loads a run's last checkpoint), announced on stderr."""
    if not path:
        raise UsageError("checkpoint=PATH is required")
    p = Path(path)
    if p.is_dir():
        latest = latest_model(p)
        if latest is None:
            raise UsageError(f"checkpoint: directory {p} holds no model_<it>.pt")
        print(f"[checkpoint] {p} is a run directory: using its latest, {latest.name}", file=sys.stderr, flush=True)
        return latest
    if not p.is_file():
        raise UsageError(f"checkpoint not found: {p}")
    return p


def load_checkpoint(path: str | Path) -> tuple[dict, RunConfig]:
    """Load a checkpoint (a file, or a run directory's latest) and the run config stored in it;
    clear errors for missing or bad files."""
    p = resolve_checkpoint(str(path))
    try:
        data = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # a torn or foreign file: pickle, zip and torch errors alike
        raise UsageError(f"checkpoint {p} cannot be read ({type(exc).__name__}): not a complete torch file") from None
    if not isinstance(data, dict) or "actor_state_dict" not in data:
        raise UsageError(f"checkpoint {p} holds no rsl-rl policy")
    infos = data.get("infos") or {}
    run = infos.get("run_config")
    if run is None:
        side = p.parent / "config.json"
        if not side.is_file():
            raise UsageError(f"checkpoint {p} carries no run config and there is no {side}")
        run = json.loads(side.read_text())
    return data, RunConfig.from_json(run, str(p))


def shipped_checkpoint(task: str) -> Path | None:
    """The policy shipped under pretrained/<task>/ (its latest model_<it>.pt), None if there is none.
    Found by pattern, so that shipping a new checkpoint leaves no stale default behind."""
    return latest_model(PRETRAINED / task)


def shipped_policy(task: str) -> Path:
    """The checkpoint play.py and benchmark.py use when given no ``checkpoint=``: the policy
    shipped for ``task``, announced on stderr."""
    registry.get(task)  # an unknown task fails here, with the closest names
    found = shipped_checkpoint(task)
    if found is None:
        raise UsageError(f"no policy shipped for {task} under {PRETRAINED / task}; give checkpoint=PATH")
    if found.is_relative_to(Path.cwd()):  # as a user would have typed it from the repository
        found = found.relative_to(Path.cwd())
    print(f"[checkpoint] no checkpoint= given: the shipped {task} policy, {found}", file=sys.stderr, flush=True)
    return found


def check_task(path: Path, run: RunConfig, tasks: list[str]) -> None:
    """With both ``checkpoint=`` and ``task=`` given, the checkpoint must be of one of those tasks."""
    for task in tasks:
        registry.get(task)  # a misspelt task= is named as such, not as a mismatch
    if tasks and run.task not in tasks:
        raise UsageError(f"checkpoint {path} was trained on {run.task!r}, not {' or '.join(map(repr, tasks))}")


def saved_env_steps(checkpoint: dict) -> int | None:
    """The env steps a checkpoint says its policy trained on over all its runs (train.py writes
    ``infos.env_steps``); None for one written before that count was kept."""
    saved = (checkpoint.get("infos") or {}).get("env_steps")
    return None if saved is None else int(saved)


def eval_env_cfg(env_cfg: Any, overrides: dict[str, Any]) -> Any:
    """The trained env, made deterministic for evaluation: no observation noise, no randomisation,
    no goal curriculum (the final goal), plus the caller's overrides."""
    fixed = {"observations.noise": False, "domain_rand.enabled": False, "curriculum.enabled": False}
    return apply_overrides(env_cfg, {**fixed, **overrides})


def load_weights(runner, checkpoint: dict, source: object) -> None:
    """Load a checkpoint's networks, optimiser and normaliser into ``runner``; one that does not
    fit (observations or network sizes other than this config's) is a UsageError naming the first
    mismatch, not torch's page of them."""
    try:
        runner.alg.load(checkpoint, None, True)
    except (RuntimeError, KeyError) as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        first = next((line for line in lines if line.startswith(("size mismatch", "Missing", "Unexpected"))),
                     lines[0] if lines else repr(exc))
        raise UsageError(f"{source} does not fit this config's networks (its observations or network sizes "
                         f"differ): {first}") from None


def make_policy(env, run: RunConfig, checkpoint: dict, device: str, sample: bool = False):
    """The checkpoint's actor as a callable obs → actions (inference mode): the Gaussian's mean,
    or with ``sample`` a draw from it as in training."""
    from rsl_rl.runners import OnPolicyRunner

    # rsl-rl prints the observation sets and both networks as it builds them: 30 lines per
    # checkpoint that training shows once and a replay or benchmark need not repeat
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, run.train.to_rsl_rl(), log_dir=None, device=device)
    load_weights(runner, checkpoint, f"the {run.task} checkpoint")
    policy = runner.get_inference_policy(device)
    if sample:
        return (lambda obs: policy(obs, stochastic_output=True)), runner
    return policy, runner
