"""Protocol files (``protocols/*.toml``): a whole experiment, written down and validated.

A protocol names tasks x methods x seeds x episodes, the failure during training, an evaluation
schedule (which policies under which failures, how often, how many episodes), success-rule
overrides, a ``[quick]`` block of overrides (``fffb run --quick``) and the paper's claims to check
(``[[expect]]``, read by the report). Every key is checked on load: an unknown key, an unknown
task / method / failure name or an out-of-range value is a :class:`ProtocolError` that names the
file, the key and what is valid.

Schema (every key but ``name``, ``tasks``, ``methods`` has a default)::

    name = "paper-cartpole"            # the results directory's name
    description = "..."
    tasks = ["cartpole-bullet"]
    methods = ["fffb"]
    seeds = 30                          # a count (seeds 0..n-1) or a list of seeds
    episodes = 300
    checkpoint_every = 50               # save agent state every K episodes (default 25; 0: never)
    max_episode_steps = 1000            # optional: override the tasks' episode limit
    imports = ["my_task.py"]            # optional: modules that register tasks / methods /
                                        # presets (a .py path relative to this file, or a
                                        # module name); imported before validation and in
                                        # every worker

    [train]
    failure = "none"                    # a preset name, an inline table, or a list of them

    [eval]
    every = 50                          # evaluate after every N training episodes and at the end
    episodes = 5                        # evaluation episodes per policy x failure
    policies = ["composed", "fb", "ff"] # a method without a mode is evaluated in the ones it has
    failures = ["none", "delay-3", {name = "delay-7", mode = "delay", steps = 7}]

    [success]                           # overrides of the tasks' success rule
    window = 30
    threshold = 950
    obvious_failure_below = 500         # a second reading: final-window mean below it

    [overrides.fffb]                    # config fields of one method
    tau = 1.0

    [quick]                             # applied by --quick; same keys as the top level
    seeds = 3
    episodes = 40

    [[expect]]                          # a claim of the paper, checked by the report
    metric = "successes"
    paper = "25 of 30"
    at_least = 22
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import importlib
import importlib.util
import json
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tasks
from protocols import failures, methods

__all__ = ["EvalSpec", "FailureEntry", "Protocol", "ProtocolError", "load", "loads"]

POLICIES = ("composed", "fb", "ff", "composed-held", "composed-mode")
#: episodes between checkpoints when a protocol does not say (0 would lose a killed run's work;
#: a run also saves at the episode boundary where Ctrl-C or SIGTERM stops it)
DEFAULT_CHECKPOINT_EVERY = 25

_TOP = {
    "name",
    "description",
    "tasks",
    "methods",
    "seeds",
    "episodes",
    "checkpoint_every",
    "max_episode_steps",
    "imports",
    "train",
    "eval",
    "success",
    "overrides",
    "quick",
    "expect",
}
_TRAIN = {"failure"}
_EVAL = {"every", "episodes", "policies", "failures"}
_SUCCESS = {"window", "threshold", "obvious_failure_below"}
#: keys of a claim; the comparison keys say what "reproduced" means
EXPECT_KEYS = {
    "metric",
    "paper",
    "task",
    "method",
    "policy",
    "failure",
    "relative_to",
    "description",
    "at_least",
    "at_most",
    "between",
}


class ProtocolError(ValueError):
    """A malformed protocol: the message names the file, the key and what is valid."""


@dataclass(frozen=True, kw_only=True)
class FailureEntry:
    """One evaluation failure: its name (a column of ``evals.parquet``) and normalized spec."""

    name: str
    spec: list[dict[str, Any]]


@dataclass(frozen=True, kw_only=True)
class EvalSpec:
    every: int = 0
    episodes: int = 5
    policies: tuple[str, ...] = ("composed",)
    failures: tuple[FailureEntry, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The schedule as ``spec.json`` records it (and the run id hashes it)."""
        return {
            "every": self.every,
            "episodes": self.episodes,
            "policies": list(self.policies),
            "failures": [{"name": f.name, "spec": f.spec} for f in self.failures],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalSpec:
        """The inverse of :meth:`to_dict` (each failure's spec is kept as given: the run id
        hashes it as it is)."""
        unknown = set(d) - {"every", "episodes", "policies", "failures"}
        if unknown:
            raise ValueError(f"unknown evaluation key(s) {sorted(unknown)}; valid: every, "
                             "episodes, policies, failures")  # fmt: skip
        entries = tuple(FailureEntry(name=str(f["name"]), spec=f["spec"])
                        for f in d.get("failures", ()))  # fmt: skip
        return cls(every=int(d.get("every", 0)), episodes=int(d.get("episodes", 5)),
                   policies=tuple(d.get("policies", ("composed",))), failures=entries)  # fmt: skip

    def due(self, trained: int, total: int) -> bool:
        """Is an evaluation due after ``trained`` of ``total`` training episodes? Every ``every``
        episodes (0: never) and at the end; never when ``episodes`` is 0."""
        if self.episodes < 1:
            return False
        return trained == total or (self.every > 0 and trained % self.every == 0)


@dataclass(frozen=True, kw_only=True)
class Protocol:
    name: str
    description: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int
    checkpoint_every: int
    max_episode_steps: int | None
    train_failure: Any
    eval: EvalSpec
    success: dict[str, Any]
    overrides: dict[str, dict[str, Any]]
    expect: tuple[dict[str, Any], ...]
    source: str = ""
    #: resolved plugin modules (absolute .py paths or module names), see :func:`import_plugins`
    imports: tuple[str, ...] = ()
    #: the resolved protocol as a dict (its hash identifies it in reports)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def hash(self) -> str:
        text = json.dumps(self.raw, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def success_rule(self, task: str) -> tasks.SuccessRule:
        """The task's success rule with the protocol's overrides applied."""
        return tasks.get(task).success.replace(**self.success)


def _suggest(word: str, valid: Any) -> str:
    close = difflib.get_close_matches(str(word), [str(v) for v in valid], n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"{hint}; valid: {', '.join(sorted(map(str, valid)))}"


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str) -> ProtocolError:
        return ProtocolError(f"{self.source}: {key}: {message}")

    def keys(self, table: dict[str, Any], valid: set[str], where: str) -> None:
        for key in table:
            if key not in valid:
                raise self.fail(f"{where}{key}", "unknown key" + _suggest(key, valid))

    def int_(self, value: Any, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.fail(key, f"must be an integer >= {minimum}, got {value!r}")
        return value

    def names(self, value: Any, key: str, valid: list[str]) -> tuple[str, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not value:
            raise self.fail(key, f"must be a non-empty list of names, got {value!r}")
        for name in value:
            if name not in valid:
                raise self.fail(key, f"unknown name {name!r}" + _suggest(name, valid))
        return tuple(value)

    def failure(self, value: Any, key: str, task_names: tuple[str, ...]) -> FailureEntry:
        """A preset name, an inline table (``name`` optional) or a list of tables."""
        name = None
        spec = value
        if isinstance(value, dict) and "name" in value:
            spec = {k: v for k, v in value.items() if k != "name"}
            name = value["name"]
            if "layers" in spec:
                spec = spec["layers"]
        if isinstance(value, str):
            name = value
        normalized: list[dict[str, Any]] = []
        for task in task_names:
            try:
                normalized = failures.validate(spec, task=task)
            except (ValueError, TypeError, KeyError) as err:
                raise self.fail(key, f"for task {task!r}: {err}") from None
        if name is None:
            name = (
                "+".join(
                    "-".join(
                        [layer["mode"]]
                        + [f"{v}" for k, v in layer.items() if k != "mode" and v is not None]
                    )
                    for layer in normalized
                )
                or "none"
            )
        return FailureEntry(name=str(name), spec=normalized)


def _merge(base: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in patch.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "overrides":
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def import_plugins(imports: tuple[str, ...] | list[str]) -> None:
    """Import the modules that register a protocol's own tasks, methods or presets: a path to a
    ``.py`` file (imported once under a name derived from its path) or a module name."""
    for item in imports:
        if item.endswith(".py"):
            path = Path(item).resolve()
            name = "fffb_plugin_" + hashlib.sha256(str(path).encode()).hexdigest()[:10]
            if name in sys.modules:
                continue
            module_spec = importlib.util.spec_from_file_location(name, path)
            if module_spec is None or module_spec.loader is None:
                raise ImportError(f"cannot import {path}")
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[name] = module
            try:
                module_spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[name]
                raise
        else:
            importlib.import_module(item)


def loads(
    text: str, *, quick: bool = False, source: str = "<string>", base: Path | None = None
) -> Protocol:
    """Parse and validate a protocol from TOML text (``quick`` applies its ``[quick]`` block);
    ``base`` is the directory that relative ``imports`` paths start from."""
    check = _Checker(source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProtocolError(f"{source}: not valid TOML: {err}") from None
    check.keys(raw, _TOP, "")
    imports = raw.get("imports", [])
    if not isinstance(imports, list) or not all(isinstance(i, str) for i in imports):
        raise check.fail("imports", f"must be a list of module names or .py paths, got {imports!r}")
    base = base or Path.cwd()
    imports = tuple(str((base / i).resolve()) if i.endswith(".py") else i for i in imports)
    try:
        import_plugins(imports)
    except (ImportError, OSError) as err:
        raise check.fail("imports", f"cannot import: {err}") from None
    quick_block = raw.pop("quick", {})
    if not isinstance(quick_block, dict):
        raise check.fail("quick", "must be a table")
    check.keys(quick_block, _TOP - {"quick", "name", "expect"}, "quick.")
    if quick:
        raw = _merge(raw, quick_block)
    for key in ("name", "tasks", "methods"):
        if key not in raw:
            raise check.fail(key, "is required")
    if not isinstance(raw["name"], str) or not raw["name"].replace("-", "").isalnum():
        raise check.fail("name", f"must be letters, digits and '-', got {raw['name']!r}")
    task_names = check.names(raw["tasks"], "tasks", tasks.names())
    method_names = check.names(raw["methods"], "methods", methods.names())

    seeds = raw.get("seeds", 1)
    if isinstance(seeds, list):
        seeds = tuple(check.int_(s, "seeds[]", 0) for s in seeds)
        if not seeds or len(set(seeds)) != len(seeds):
            raise check.fail("seeds", f"must be a non-empty list of distinct seeds, got {seeds}")
    else:
        seeds = tuple(range(check.int_(seeds, "seeds", 1)))
    episodes = check.int_(raw.get("episodes", 100), "episodes", 1)
    checkpoint_every = check.int_(
        raw.get("checkpoint_every", DEFAULT_CHECKPOINT_EVERY), "checkpoint_every", 0
    )
    limit = raw.get("max_episode_steps")
    if limit is not None:
        limit = check.int_(limit, "max_episode_steps", 1)

    train = raw.get("train", {})
    check.keys(train, _TRAIN, "train.")
    train_failure = check.failure(train.get("failure", "none"), "train.failure", task_names)

    ev = raw.get("eval", {})
    check.keys(ev, _EVAL, "eval.")
    policies = ev.get("policies", ["composed"])
    for p in policies if isinstance(policies, list) else [policies]:
        if p not in POLICIES:
            raise check.fail("eval.policies", f"unknown policy {p!r}" + _suggest(p, POLICIES))
    entries = tuple(
        check.failure(f, f"eval.failures[{i}]", task_names)
        for i, f in enumerate(ev.get("failures", ["none"]))
    )
    if len({e.name for e in entries}) != len(entries):
        raise check.fail("eval.failures", "failure names must be distinct")
    eval_spec = EvalSpec(
        every=check.int_(ev.get("every", 0), "eval.every", 0),
        episodes=check.int_(ev.get("episodes", 5), "eval.episodes", 0),
        policies=tuple(policies),
        failures=entries,
    )

    success = raw.get("success", {})
    check.keys(success, _SUCCESS, "success.")
    if "window" in success:
        check.int_(success["window"], "success.window", 1)
    for key in ("threshold", "obvious_failure_below"):
        if key in success and not isinstance(success[key], int | float):
            raise check.fail(f"success.{key}", f"must be a number, got {success[key]!r}")

    overrides = raw.get("overrides", {})
    for method, fields in overrides.items():
        if method not in method_names:
            raise check.fail(
                f"overrides.{method}",
                "not one of this protocol's methods" + _suggest(method, method_names),
            )
        try:
            methods.check_overrides(method, fields)
        except (ValueError, KeyError, TypeError) as err:
            raise check.fail(f"overrides.{method}", str(err)) from None

    expect = raw.get("expect", [])
    for i, claim in enumerate(expect):
        check.keys(claim, EXPECT_KEYS, f"expect[{i}].")
        if "metric" not in claim:
            raise check.fail(f"expect[{i}].metric", "is required")
        if not {"at_least", "at_most", "between"} & set(claim):
            raise check.fail(f"expect[{i}]", "needs one of at_least, at_most, between")

    return Protocol(
        name=raw["name"],
        description=raw.get("description", ""),
        tasks=task_names,
        methods=method_names,
        seeds=seeds,
        episodes=episodes,
        checkpoint_every=checkpoint_every,
        max_episode_steps=limit,
        train_failure=train_failure.spec,
        eval=eval_spec,
        success=success,
        overrides=overrides,
        expect=tuple(expect),
        source=source,
        imports=imports,
        raw=raw,
    )


def load(path: str | Path, *, quick: bool = False) -> Protocol:
    """Load and validate a protocol file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ProtocolError(f"{path}: cannot read: {err.strerror}") from None
    return loads(text, quick=quick, source=str(path), base=path.parent)
