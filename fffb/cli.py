"""The ``fffb`` command: thin, parses arguments and delegates.

This is the one module of ``fffb/`` that imports the rest of the suite (tasks, protocols,
reports): it sits on the top floor of the dependency graph (see DESIGN.md).

Exit codes: 0 success, 1 a run or check failed, 2 bad input (an unknown name, a bad value).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["console", "main"]


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit code 2."""


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(header, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += [
        "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows
    ]
    return "\n".join(lines)


def _get_task(name: str):
    import tasks

    try:
        return tasks.get(name)
    except tasks.UnknownTaskError as err:
        raise UsageError(str(err)) from None


def cmd_tasks(args: argparse.Namespace) -> int:
    import tasks

    if args.name:
        spec = _get_task(args.name)
        print(f"{spec.name}: {spec.description}")
        print(
            f"gymnasium id: {spec.gym_id}; action size {spec.action_size}; "
            f"episode limit {spec.max_episode_steps}; success: {spec.success.describe()}"
        )
        if spec.failure_presets:
            print("failure presets: " + ", ".join(sorted(spec.failure_presets)))
        print(_table([[str(i), lab] for i, lab in enumerate(spec.obs_labels)], ["index", "label"]))
        return 0
    rows = []
    for name in tasks.names(args.tag):
        s = tasks.get(name)
        rows.append(
            [
                name,
                str(s.obs_size),
                str(s.action_size),
                str(s.max_episode_steps),
                s.success.describe(),
            ]
        )
    print(_table(rows, ["task", "obs", "act", "limit", "success rule"]))
    return 0


def cmd_methods(args: argparse.Namespace) -> int:
    from protocols import methods

    rows = [[n, ",".join(methods.modes(n)), methods.describe(n)] for n in methods.names()]
    print(_table(rows, ["method", "modes", "description"]))
    return 0


def cmd_failures(args: argparse.Namespace) -> int:
    from protocols import failures

    if args.task:
        _get_task(args.task)
    print(failures.describe(task=args.task))
    return 0


def _parse_overrides(items: Sequence[str]) -> dict[str, object]:
    import json

    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set takes FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value  # a bare string, e.g. --set composition=sum
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from protocols import methods
    from protocols.run import RunSpec
    from protocols.train import train_run

    _check_env_workers(args)
    _get_task(args.task)
    if args.method not in methods.names():
        raise UsageError(
            f"unknown method {args.method!r}; valid methods: " + ", ".join(methods.names())
        )
    if args.device and args.device != "cpu" and not methods.batchable(args.method):
        raise UsageError(
            f"--device {args.device}: {args.method} runs on the CPU (only the seed-batched FB/FF "
            "methods have a device learner: "
            + ", ".join(filter(methods.batchable, methods.names()))
            + ")"
        )
    try:
        spec = RunSpec(
            task=args.task,
            method=args.method,
            seed=args.seed,
            episodes=args.episodes,
            overrides=_parse_overrides(args.set),
            train_failure=args.failure,
            max_episode_steps=args.max_episode_steps,
        )
        # build once to validate overrides and the failure before any work is written
        from protocols import failures

        failures.validate(spec.train_failure, task=spec.task)
        methods.check_overrides(spec.method, spec.overrides)
    except (ValueError, TypeError, KeyError) as err:
        raise UsageError(str(err)) from None
    out = Path(args.out)
    bar = tqdm(
        total=spec.episodes,
        desc=f"{spec.task} {spec.method} seed {spec.seed}",
        unit="ep",
        disable=args.quiet,
    )

    def progress(row: dict) -> None:
        post = {"score": f"{row['score']:.0f}"}
        if "w" in row:
            post["w"] = f"{row['w']:.2f}"
        bar.set_postfix(post)
        bar.update(1)

    from protocols.interrupt import EXIT_INTERRUPTED, stop_on_signals
    from protocols.run import StaleRunError
    from protocols.store import RunDirError, check_run_dir, claim

    _check_writable(out, "--out")
    notice = "stopping: the run saves at the end of its current episode (Ctrl-C again aborts)"
    try:
        check_run_dir(out, spec.run_id)  # before the claim writes its lock file there
        with claim([out]) as (_, busy), stop_on_signals(notice) as stop:
            if busy:
                raise UsageError(f"{out} is being trained by another process ({busy[out]}); "
                                 "nothing was written: wait for it to end")  # fmt: skip
            result = train_run(spec, out, progress=progress, should_stop=stop,
                               env_workers=args.env_workers)  # fmt: skip
    except (RunDirError, StaleRunError) as err:
        raise UsageError(str(err)) from None
    finally:
        bar.close()
    if result.interrupted_at is not None:
        print(f"interrupted: 1 run saved at episode {result.interrupted_at} in {out}; rerun the "
              "same command to resume")  # fmt: skip
        return EXIT_INTERRUPTED
    final = spec_final(spec, result.episodes)
    verb = "already done, nothing trained:" if result.already_done else "wrote"
    print(
        f"{verb} {out}: {len(result.episodes)} episodes, final-window score {final:.1f}"
        + ("; DIVERGED" if result.diverged else "")
    )
    return 1 if result.diverged else 0


def _check_writable(path: Path, what: str) -> None:
    """UsageError unless ``path`` (or the nearest folder above it that exists) can be written."""
    import os

    probe = Path(path).absolute()
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"{what} {path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{what} {path}: {probe} is not writable by this user; choose another")


def _check_env_workers(args: argparse.Namespace) -> None:
    if args.env_workers < 0:
        raise UsageError(
            f"--env-workers must be >= 0 (0: the envs step in the learner's process; K >= 1: in "
            f"K worker processes per group of seeds), got {args.env_workers}"
        )


def _add_env_workers_option(p: argparse.ArgumentParser) -> None:
    """``--env-workers`` (``fffb train``, ``fffb run``): :mod:`protocols.envpool`."""
    p.add_argument(
        "--env-workers",
        type=int,
        default=0,
        metavar="K",
        help="step a seed-batched group's envs in K worker processes at once, e.g. when its "
        "learner runs on a GPU (default 0: in the learner's process, one after another); the "
        "numbers are the same either way; baselines step their env in their own process",
    )


def cmd_run(args: argparse.Namespace) -> int:
    from protocols import runner, spec, store

    try:
        protocol = spec.load(args.protocol, quick=args.quick)
    except spec.ProtocolError as err:
        raise UsageError(str(err)) from None
    if args.seeds is not None:
        if args.seeds < 1:
            raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
        import dataclasses

        protocol = dataclasses.replace(
            protocol, seeds=tuple(range(args.seeds)), raw={**protocol.raw, "seeds": args.seeds}
        )
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    _check_env_workers(args)
    _check_writable(Path(args.out), "--out")
    planned = runner.expand(protocol, Path(args.out))
    root = Path(args.out) / protocol.name
    methods = protocol.methods
    if args.methods is not None:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        unknown = [m for m in methods if m not in protocol.methods]
        if unknown or not methods:
            raise UsageError(
                f"--methods {args.methods!r}: {', '.join(unknown) or 'no method'} not in "
                f"{protocol.name}; its methods: {', '.join(protocol.methods)}"
            )
        planned = [p for p in planned if p.spec.method in methods]
    print(
        f"{protocol.name}: {len(planned)} runs ({len(protocol.tasks)} tasks x "
        f"{len(methods)} methods x {len(protocol.seeds)} seeds, "
        f"{protocol.episodes} episodes) -> {root}"
    )
    store_protocol(protocol, root)  # first: a report of partial results knows the claims
    from protocols.run import StaleRunError

    try:
        summary = runner.run(
            planned,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            progress=not args.quiet,
            batch=not args.no_batch,
            env_workers=args.env_workers,
        )
    except (RuntimeError, StaleRunError) as err:  # e.g. Ray absent; a run of an older config
        raise UsageError(str(err)) from None
    print(
        f"done {summary.done}, skipped (already done) {summary.skipped}, failed "
        f"{summary.failed}, diverged {summary.diverged}; wall {summary.wall_s:.1f} s, "
        f"sum of run times {summary.run_s:.1f} s"
    )
    if summary.busy:
        holders = sorted(set(summary.busy.values()))
        print(
            f"busy: {len(summary.busy)} runs are being trained by another process "
            f"({'; '.join(holders[:3])}{'; ...' if len(holders) > 3 else ''}), left to it; "
            "rerun this command after it ends to check that they finished"
        )
    if summary.interrupted or summary.not_started:
        from protocols.interrupt import EXIT_INTERRUPTED

        episodes = sorted(set(summary.interrupted.values()))
        at = (f"at episode {episodes[0]}" if len(episodes) == 1
              else f"at episodes {episodes[0]}-{episodes[-1]}") if episodes else ""  # fmt: skip
        print(
            f"interrupted: {len(summary.interrupted)} runs saved {at}, {summary.not_started} "
            "not started; rerun the same command to resume"
        )
        return EXIT_INTERRUPTED
    if summary.failed:
        for run_dir in runner.status(root)["failed"]:
            print(f"  failed: {run_dir} (see {run_dir / store.ERROR})")
    return 0 if summary.ok else 1


def store_protocol(protocol, root: Path) -> None:
    """Keep the resolved protocol beside its runs, so a report knows the claims to check."""
    from protocols import store

    store.write_json(
        root / store.PROTOCOL,
        {
            "name": protocol.name,
            "hash": protocol.hash,
            "source": protocol.source,
            "imports": list(protocol.imports),
            "protocol": protocol.raw,
        },
    )


def cmd_status(args: argparse.Namespace) -> int:
    from protocols import runner, store

    root = Path(args.dir)
    if not root.is_dir():
        raise UsageError(f"no such results directory: {root}")
    rows = runner.status_rows(root)
    if not rows:
        raise UsageError(
            f"{root} holds no runs (no spec.json below it): give a results store, e.g. the "
            "--out of fffb run followed by the protocol's name (results/smoke)"
        )
    kinds = ("done", "running", "incomplete", "failed")
    counts = {k: sum(r["status"] == k for r in rows) for k in kinds}
    if not counts["running"]:
        del counts["running"]  # shown only when a process on this machine trains one
    print(f"{root}: {len(rows)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    table = [[r["status"], r["task"], r["method"], str(r["seed"]), r["episodes"],
              "-" if r["score"] is None else f"{r['score']:.1f}"] for r in rows]  # fmt: skip
    window = sorted({r["window"] for r in rows})
    last = f"last {window[0]}" if len(window) == 1 else "success window"
    print(_table(table, ["status", "task", "method", "seed", "episodes", f"score ({last})"]))
    for run_dir in runner.status(root)["failed"]:
        print(f"  failed: {run_dir} (see {run_dir / store.ERROR})")
    holders = sorted({r["holder"] for r in rows if r["status"] == "running"})
    if holders:
        print(f"  running: trained now by {'; '.join(holders)} (episodes as of the last save)")
    return 0


def _export_policy(args: argparse.Namespace) -> int:
    from fffb import export
    from protocols import policy

    if args.dest is not None or args.policies:
        raise UsageError("--policy exports one run's policy: give RUN --policy P --out FILE only")
    if not args.out:
        raise UsageError("--policy needs --out FILE")
    _check_writable(Path(args.out).parent, "--out")
    _import_store_plugins(Path(args.dir).parent)
    try:
        agent, info = policy.load(args.dir)
    except policy.PolicyError as err:
        raise UsageError(str(err)) from None
    from fffb import FFFBAgent

    if not isinstance(agent, FFFBAgent):
        raise UsageError(
            f"export covers the FB/FF method and its ablations; {info['info'].get('method')} is "
            f"a {type(agent).__name__}"
        )
    try:
        export.export(agent, args.policy, args.out, args.format)
    except (RuntimeError, ValueError) as err:
        raise UsageError(str(err)) from None
    what = "the observation" if args.policy != "ff" else "nothing (call it with None)"
    print(f"wrote {args.out}: {args.format} module of the {args.policy} policy; takes {what}, "
          "returns the action; reset() at an episode start")  # fmt: skip
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from protocols import store

    if args.policy is not None:
        return _export_policy(args)
    if args.dest is None:
        raise UsageError("give DEST (a store copy) or --policy with --out (a policy export)")
    source = Path(args.dir)
    if not source.is_dir():
        raise UsageError(f"no such results directory: {source}")
    _check_writable(Path(args.dest), "DEST")
    copied = store.export_finished(source, Path(args.dest), policies=args.policies)
    kept = "with their policies" if args.policies else "no policies"
    print(f"copied {len(copied)} finished runs of {source} to {args.dest} (no checkpoints, {kept})")
    return 0


POLICIES = ("composed", "fb", "ff", "composed-held", "composed-mode")


def cmd_eval(args: argparse.Namespace) -> int:
    import json
    import time

    from protocols import evaluate, failures, store

    target = Path(args.target)
    if not target.is_dir():
        raise UsageError(f"no such run or results directory: {target}")
    try:
        chosen = [evaluate.parse_failure(f) for f in args.failure]
        chosen += [f for s in args.sweep for f in evaluate.parse_sweep(s)]
    except ValueError as err:
        raise UsageError(str(err)) from None
    if not chosen:
        raise UsageError("nothing to evaluate under: give --failure and/or --sweep")
    if len({f.name for f in chosen}) != len(chosen):
        raise UsageError("a failure is given twice")
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    bad = [p for p in policies if p not in POLICIES]
    if bad or not policies:
        raise UsageError(f"--policies: {', '.join(bad) or 'none'}; valid: {', '.join(POLICIES)}")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    _import_store_plugins(target if (target / store.PROTOCOL).exists() else target.parent)
    ready, skipped = evaluate.runs_with_policies(target, policies)
    for run, why in skipped:
        print(f"skipped {run}: {why}")
    if not ready:
        raise UsageError(
            f"{target} holds no finished run with a {evaluate.store.POLICY} and one of the "
            f"policies {', '.join(policies)}" + (f" ({skipped[0][1]})" if len(skipped) == 1 else "")
        )
    for task in {json.loads((r / "spec.json").read_text())["run"]["task"] for r in ready}:
        for f in chosen:  # every spec checked against every task before any episode
            try:
                failures.validate(f.spec, task)
            except ValueError as err:
                raise UsageError(f"{f.name} on {task}: {err}") from None
    print(f"evaluating {len(ready)} runs x {len(chosen)} failures x {args.episodes} episodes "
          f"per policy ({', '.join(policies)}); results in each run's "
          f"{evaluate.EVALS_EXTRA}")  # fmt: skip
    start = time.perf_counter()
    for i, run in enumerate(ready, 1):
        rows = evaluate.evaluate_run(run, chosen, policies, args.episodes, args.seed)
        means = rows.groupby("policy", sort=False)["score"].mean() if len(rows) else {}
        elapsed = time.perf_counter() - start
        eta = elapsed / i * (len(ready) - i)
        print(f"[{i}/{len(ready)}] {run.name}: " + ", ".join(
            f"{p} {m:.1f}" for p, m in dict(means).items()) + f" (mean over failures); "
            f"ETA {eta:.0f} s", flush=True)  # fmt: skip
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from protocols import evaluate, policy, render

    run = Path(args.run)
    if not (run / "spec.json").exists():
        raise UsageError(f"{run} is not a run directory (no spec.json)")
    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    out = Path(args.out)
    if out.suffix not in (".gif", ".mp4"):
        raise UsageError(f"--out must end in .gif or .mp4, got {out.name!r}")
    _check_writable(out.parent, "--out")
    _import_store_plugins(run.parent)
    failure = evaluate.parse_failure(args.failure)
    try:
        r = render.rollout(run, args.policy, failure.spec, seed=args.seed, every=args.every,
                           name=failure.name)  # fmt: skip
        render.write_video(r, out, fps=args.fps)
    except (policy.PolicyError, ValueError) as err:
        raise UsageError(str(err)) from None
    active = sum(r.active)
    print(f"{out}: {len(r.frames)} frames of {r.steps} steps, score {r.score:.1f}, failure "
          f"active on {active} steps")  # fmt: skip
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    import reports

    root = Path(args.dir)
    _check_writable(Path(args.out) if args.out else root / "report", "--out")
    _import_store_plugins(root)
    return reports.cli_main(args.dir, args.out, reps=args.reps, seed=args.seed, check=args.check)


def _import_store_plugins(root: Path) -> None:
    """Import the modules that the protocols of a store imported (their tasks, methods or
    presets), as recorded in each ``protocol.json``: a report of such a store must know them. One
    that cannot be imported is named on stderr; the report goes on without it."""
    import json

    from protocols import store
    from protocols.spec import import_plugins

    files = [root / store.PROTOCOL] if (root / store.PROTOCOL).exists() else []
    files += sorted(root.glob(f"*/{store.PROTOCOL}"))
    for path in files:
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        imports = stored.get("imports")
        if imports is None:  # recorded before resolved imports were stored: resolve as spec.load
            base = Path(stored.get("source") or path).parent
            imports = [str((base / i).resolve()) if i.endswith(".py") else i
                       for i in stored.get("protocol", {}).get("imports", [])]  # fmt: skip
        for item in imports:
            try:
                import_plugins([item])
            except Exception as err:
                print(f"fffb report: warning: cannot import {item} (from {path}): {err}",
                      file=sys.stderr)  # fmt: skip


def spec_final(spec, episodes) -> float:
    import tasks

    return tasks.get(spec.task).success.final_score(episodes["score"].tolist())


def _check_device() -> None:
    """A bad ``--device`` (or one the kernels cannot use) fails before any work is planned."""
    from fffb import fused
    from fffb.device import default_device

    try:
        device = default_device()
    except ValueError as err:
        raise UsageError(f"--device: {err}") from None
    if device.type != "cpu" and fused.default_kernels() == "compiled":
        raise UsageError(
            f"--kernels compiled (inductor's C++ program) runs on the CPU only; with --device "
            f"{device} use --kernels eager or fused"
        )


def _add_kernels_option(p: argparse.ArgumentParser) -> None:
    """``--kernels`` (``fffb train``, ``fffb run``): :data:`fffb.fused.KERNELS`."""
    p.add_argument(
        "--kernels",
        choices=("eager", "fused", "compiled"),
        default=None,
        help="how the FB/FF method's update is computed (default: $FFFB_KERNELS, else fused; "
        "compiled: the whole update as one torch.compile program, which takes minutes to "
        "compile once per machine and is faster for one seed and small groups)",
    )


def _add_keep_checkpoints_option(p: argparse.ArgumentParser) -> None:
    """``--keep-checkpoints`` (``fffb train``, ``fffb run``): ``protocols.run.keep_checkpoints``."""
    p.add_argument(
        "--keep-checkpoints",
        action="store_true",
        help="keep every checkpoint, as RUN/checkpoints/episode-NNNN.pt (~6 MB each for fffb on "
        "cart-pole), to replay or probe a run from any of them (python -m protocols.replay "
        "RUN --checkpoint ...); the run's numbers are the same either way",
    )


def _add_device_option(p: argparse.ArgumentParser) -> None:
    """``--device`` (``fffb train``, ``fffb run``): :mod:`fffb.device`."""
    p.add_argument(
        "--device",
        default=None,
        metavar="DEVICE",
        help="where the FB/FF method's learner computes: cpu, cuda or cuda:K (default: "
        "$FFFB_DEVICE, else cpu); envs, draws and checkpoints stay on the CPU, baselines run "
        "on the CPU; a GPU's runs are other runs than the CPU's (recorded, never mixed)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fffb", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE_OR_PY",
        help="import a module (or a .py file) that registers tasks, methods or "
        "failure presets before running the command; repeatable",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the tasks, or show one task's observation labels")
    p.add_argument("name", nargs="?", help="a task name: print its observation labels")
    p.add_argument("--tag", help="only tasks with this tag (e.g. paper, dmc, quick)")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("methods", help="list the registered methods and their act modes")
    p.set_defaults(func=cmd_methods)

    p = sub.add_parser("failures", help="list failure modes and presets with their parameters")
    p.add_argument("--task", help="include this task's own presets")
    p.set_defaults(func=cmd_failures)

    p = sub.add_parser("train", help="train one method on one task for one seed")
    p.add_argument("--task", required=True)
    p.add_argument("--method", default="fffb")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--out", required=True, help="the run directory to write")
    p.add_argument("--failure", default="none", help="failure preset during training")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a method config field (JSON value), repeatable",
    )
    p.add_argument("--max-episode-steps", type=int, default=None)
    _add_env_workers_option(p)
    _add_kernels_option(p)
    _add_device_option(p)
    _add_keep_checkpoints_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("run", help="run a protocol (a sweep), skipping runs already done")
    p.add_argument("protocol", help="a protocol file, e.g. protocols/smoke.toml")
    p.add_argument("--quick", action="store_true", help="apply the protocol's [quick] block")
    p.add_argument("--out", default="results", help="results root (default: results)")
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="run seeds 0..N-1 instead of the protocol's (run ids do not change, so "
        "a larger count reuses the runs already done)",
    )
    p.add_argument(
        "--methods",
        default=None,
        metavar="M[,M...]",
        help="run only these of the protocol's methods (the store and its protocol.json stay "
        "the whole protocol's; the other methods' runs are left as they are)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes (default: this machine's CPU count); with --backend ray, how many work "
        "items a group of seeds is split into (give the cluster's CPU count)",
    )
    p.add_argument(
        "--no-batch",
        action="store_true",
        help="one process per run (default: the seeds of a batchable method train as one batch)",
    )
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    _add_env_workers_option(p)
    _add_kernels_option(p)
    _add_device_option(p)
    _add_keep_checkpoints_option(p)
    p.add_argument("--address", default=None, help="Ray cluster address (default: start one)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="write report.md / report.html from a results directory")
    p.add_argument("dir", help="a protocol's results directory (or a root of several)")
    p.add_argument("--out", default=None, help="output directory (default: DIR/report)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument(
        "--check",
        action="store_true",
        help="exit 1 when a claim is not reproduced or not evaluable",
    )
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "export",
        help="copy a store's finished runs (no checkpoints), e.g. to reference-results/; or, "
        "with --policy, one run's trained policy as a TorchScript module",
        description="fffb export STORE DEST [--policies]: copy a store's finished runs. "
        "fffb export RUN --policy fb|ff|composed --out FILE [--format torchscript|onnx]: the "
        "run's trained policy as a standalone module that keeps its ESN state inside.",
    )
    p.add_argument("dir", help="a protocol's results directory (or, with --policy, a run)")
    p.add_argument("dest", nargs="?", help="where to copy them (e.g. reference-results/<name>)")
    p.add_argument("--policy", choices=POLICIES, default=None,
                   help="export this policy of the run DIR instead")  # fmt: skip
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript")
    p.add_argument("--out", default=None, help="the exported file (with --policy)")
    p.add_argument("--policies", action="store_true",
                   help="copy each run's trained policy.pt too (~1 MB a run)")  # fmt: skip
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "eval",
        help="evaluate finished runs' trained policies under any failures (evals-extra.parquet)",
        description="Evaluate the trained policies (policy.pt) of a finished run, or of every "
        "finished run of a store, under failures the protocol did not list. Each policy meets "
        "the same failure traces (paired reset seeds); results go to each run's "
        "evals-extra.parquet, apart from the protocol's evaluations, and the report shows them.",
    )
    p.add_argument("target", help="a run directory or a results store")
    p.add_argument(
        "--failure",
        action="append",
        default=[],
        metavar="PRESET_OR_JSON",
        help="a preset of the run's task (fffb failures) or a JSON spec, e.g. "
        """'{"mode": "delay", "steps": 5}'; repeatable""",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="MODE:PARAM=V1,V2,...",
        help="a severity sweep, e.g. delay:steps=0,1,2,3,5,8 or packet_loss:p=0,0.1,0.3,0.5 "
        "(fixed parameters as :NAME=VALUE); repeatable",
    )
    p.add_argument(
        "--policies",
        default="composed,fb,ff",
        help="comma-separated (default: composed,fb,ff; those the method has)",
    )
    p.add_argument("--episodes", type=int, default=5, help="episodes per policy and failure")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="base of the paired reset seeds (default: each run's own seed, as its protocol "
        "evaluations)",
    )
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", help="render one episode of a finished run's trained policy")
    p.add_argument("run", help="a finished run's directory (holding policy.pt)")
    p.add_argument("--policy", default="composed", choices=POLICIES)
    p.add_argument("--failure", default="none", help="a preset or a JSON spec (default: none)")
    p.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    p.add_argument("--seed", type=int, default=None,
                   help="reset seed (default: the run's first evaluation episode's)")  # fmt: skip
    p.add_argument("--every", type=int, default=2, help="a frame every N steps (default: 2)")
    p.add_argument("--fps", type=int, default=25)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("status", help="show done / incomplete / failed runs of a results dir")
    p.add_argument("dir")
    p.set_defaults(func=cmd_status)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "kernels", None):  # read by fffb.fused.default_kernels, here and in workers
        os.environ["FFFB_KERNELS"] = args.kernels
    if getattr(args, "device", None):  # read by fffb.device.default_device, here and in workers
        os.environ["FFFB_DEVICE"] = args.device
    if getattr(args, "keep_checkpoints", False):  # read by protocols.run, here and in workers
        os.environ["FFFB_KEEP_CHECKPOINTS"] = "1"
    try:
        if getattr(args, "device", None) or getattr(args, "kernels", None):
            _check_device()
        if args.imports:
            from protocols.spec import import_plugins

            try:
                import_plugins(
                    [str(Path(i).resolve()) if i.endswith(".py") else i for i in args.imports]
                )
            except (ImportError, OSError) as err:
                raise UsageError(f"--import: {err}") from None
        return int(args.func(args) or 0)
    except UsageError as err:
        print(f"fffb {args.command}: error: {err}", file=sys.stderr)
        return 2


#: commands that only read results and write files (no worker processes, no Ray, no env):
#: :func:`console` ends their process without Python's teardown, see there
READ_ONLY = frozenset({"tasks", "methods", "failures", "report", "export", "status"})


def console() -> None:
    """The ``fffb`` script: :func:`main`, then the exit.

    After a read-only command (:data:`READ_ONLY`), the process ends with ``os._exit`` once its
    output is flushed. Python's teardown there has nothing left to do but free memory, and it
    can abort the process: pyarrow's thread pools, started by the parquet reads, are destroyed
    while a worker thread is still joinable ("terminate called without an active exception",
    exit status -6 after the command's work and output were complete; apache/arrow#34314, open
    in pyarrow 26). Other commands exit normally, so that their atexit handlers (Ray,
    multiprocessing) run, and so does every command under a tracer or profiler (coverage,
    ``python -m cProfile``), which writes its results at exit.
    """
    argv = sys.argv[1:]
    rc = main(argv)  # bad arguments exit in there, with argparse's message
    watched = sys.gettrace() is not None or sys.getprofile() is not None
    if not watched and build_parser().parse_known_args(argv)[0].command in READ_ONLY:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    console()
