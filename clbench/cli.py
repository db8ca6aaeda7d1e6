"""The ``clbench`` command line.

User errors print one line on stderr and exit 2, before anything is written; programming
errors still raise.  Heavy imports (torch, mujoco) happen inside the commands, so ``--help``
stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path
from typing import Any, NoReturn

from clbench.errors import ClbenchError

EXIT_USER_ERROR = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        sys.stderr.write(f"clbench: error: {message}\n")
        raise SystemExit(EXIT_USER_ERROR)


def _seed(text: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="clbench", description="Continual robot learning benchmark: one protocol, same tasks.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="learn a task sequence with a method and evaluate after each task")
    run.add_argument("--method", required=True, help="method name (see `clbench list`)")
    run.add_argument("--seq", required=True, help="sequence name or comma list of tasks, e.g. peg,door")
    run.add_argument("--seed", type=_seed, default=0)
    run.add_argument("--out", type=Path, default=Path("runs"), help="output root (default runs/)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value: KEY (method), task.KEY, teacher.KEY, protocol.KEY; KEY@TASK for one task")
    run.add_argument("--task-aware", action="store_true", help="hand methods the true task id instead of inferring it")
    run.add_argument("--resume", action="store_true", help="continue an interrupted run from its last checkpoint")
    run.add_argument("--force", action="store_true", help="redo a run whose directory already exists")
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                     help="write recording.rrd and figures/ (default on)")

    sub.add_parser("list", help="list tasks, sequences and methods")
    keys = sub.add_parser("keys", help="the --set keys of a method (and of a task, its teacher and the protocol), "
                                       "with defaults, bounds and help")
    keys.add_argument("method", help="method name (see `clbench list`)")
    keys.add_argument("--task", default=None, help="also the task.KEY and teacher.KEY keys of this task, and protocol.KEY")

    teacher = sub.add_parser("teacher", help="show a task's teacher dataset (shipped, cached or generated now)")
    teacher.add_argument("--task", required=True)
    teacher.add_argument("--algo", default=None, choices=("ilqr", "mdgps", "pilqr", "expert"),
                         help="teacher algorithm (default: the task's own teacher)")
    teacher.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                         help="teacher.KEY=VALUE or task.KEY=VALUE")
    teacher.add_argument("--regenerate", action="store_true",
                         help="rebuild the dataset into the user cache (not the shipped one) and compare it with the shipped dataset")
    board = sub.add_parser("leaderboard", help="publish runs to, show or render leaderboards")
    bsub = board.add_subparsers(dest="board_command", required=True, parser_class=_Parser)
    pub = bsub.add_parser("publish", help="add finished runs' rows to their sequence's leaderboard")
    pub.add_argument("runs", nargs="+", type=Path)
    pub.add_argument("--dir", type=Path, default=Path("runs/leaderboards"),
                     help="leaderboard folder (default runs/leaderboards; leaderboards/ is written by `clbench reproduce`)")
    pub.add_argument("--replace", action="store_true", help="overwrite a row of the same run id whose results differ")
    show = bsub.add_parser("show", help="mean and CIs across seeds")
    show.add_argument("--seq", default=None, help="only this sequence (comma list or file stem)")
    show.add_argument("--dir", type=Path, default=Path("leaderboards"))
    show.add_argument("--robustness", action="store_true", help="add each perturbation's control -> perturbed success (clbench evaluate)")
    summ = bsub.add_parser("summary", help="rewrite the results table of a markdown file (the README) from the reports")
    summ.add_argument("--dir", type=Path, default=Path("leaderboards"), help="folder of the reproduction reports (default leaderboards)")
    summ.add_argument("--readme", type=Path, default=Path("README.md"), help="the file whose results block is rewritten")
    rend = bsub.add_parser("render", help="write index.md and index.html with figures")
    rend.add_argument("--dir", type=Path, default=Path("leaderboards"))

    sw = sub.add_parser("sweep", help="run methods x sequences x seeds x variations; skip finished, resume broken")
    sw.add_argument("--methods", required=True, help="comma list of methods")
    sw.add_argument("--seq", action="append", required=True, help="a sequence (repeat for several; each may be a comma list)")
    sw.add_argument("--seeds", default="0:5", help="START:STOP or a comma list (default 0:5)")
    sw.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2", help="alternatives to sweep over (repeatable)")
    sw.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    sw.add_argument("--executor", choices=("local", "ray"), default="local")
    sw.add_argument("--workers", type=int, default=1)
    sw.add_argument("--ray-address", default=None, help="an existing Ray cluster (default: a private local one)")
    sw.add_argument("--out", type=Path, default=Path("runs"))
    sw.add_argument("--task-aware", action="store_true")

    rep = sub.add_parser("reproduce", help="reproduce a seed paper's table (writes leaderboards/)")
    rep.add_argument("target", help="pgpl-table2, pgpl-sweep, pgpl-table1, smtgps-table2, smtgps-table3, smtgps-fig4, baselines-sweep, baselines-peg-door, tasks, baselines-pendulum")
    rep.add_argument("--seeds", default=None, help="START:STOP or a comma list (default: the target's budget, 0:5 for the papers' tables)")
    rep.add_argument("--methods", default=None, help="only these methods of the target (comma list; the report is then TARGET.methods-M.md)")
    rep.add_argument("--seq", action="append", default=None, help="only the runs on tasks of this sequence (repeatable; the report is then TARGET.seq-S.md, but tasks.md for tasks, which names what it leaves out)")
    rep.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="passed to every run; the report then says it is not the paper's budget")
    rep.add_argument("--runs", type=Path, default=Path("runs"), help="root of the run dirs (default runs/)")
    rep.add_argument("--leaderboards", type=Path, default=Path("leaderboards"))
    rep.add_argument("--replace", action="store_true", help="overwrite leaderboard rows of the same run ids whose results differ")
    rep.add_argument("--executor", choices=("local", "ray"), default="local")
    rep.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help="parallel runs (default: one per core; runs pin torch to 1 thread, so numbers do not depend on it)")

    ev = sub.add_parser("evaluate", help="re-evaluate a finished run under perturbed dynamics or sensing, beside a control arm")
    ev.add_argument("run", type=Path, help="a finished run dir")
    ev.add_argument("--perturb", action="append", default=[], metavar="KEY=VALUE",
                    help="mass, damping, friction, gain (scales; 1 = none), obs_noise (std), action_delay (steps); repeatable, applied together")
    ev.add_argument("--after-task", type=int, default=None, help="only the row after this task (0-based; default every row)")
    ev.add_argument("--force", action="store_true", help="replace an evaluation of the same perturbation made before")

    view = sub.add_parser("view", help="open a run's recording in the rerun viewer")
    view.add_argument("run", type=Path)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "list":
            return _cmd_list()
        if args.command == "keys":
            return _cmd_keys(args)
        if args.command == "teacher":
            return _cmd_teacher(args)
        if args.command == "leaderboard":
            return _cmd_leaderboard(args)
        if args.command == "sweep":
            return _cmd_sweep(args)
        if args.command == "reproduce":
            return _cmd_reproduce(args)
        if args.command == "view":
            return _cmd_view(args)
        if args.command == "evaluate":
            return _cmd_evaluate(args)
    except ClbenchError as exc:
        sys.stderr.write(f"clbench: error: {exc}\n")
        return EXIT_USER_ERROR
    except BrokenPipeError:  # the reader went away (``clbench list | head``): nothing left to say
        sys.stderr = open(os.devnull, "w")  # noqa: SIM115  (Python flushes stderr at exit)
        return 0
    except OSError as exc:  # a file system that refuses a write or a read part-way (full, read-only, gone)
        where = f"{exc.filename}: " if exc.filename else ""
        sys.stderr.write(f"clbench: error: {where}{exc.strerror or exc}\n")
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        sys.stderr.write("clbench: interrupted\n")
        return 130
    return 1


def _one_line_warnings() -> None:
    def show(message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
        sys.stderr.write(f"clbench: warning: {message}\n")

    warnings.showwarning = show


def _check_names(method: str, seq: str, overrides: list[str]) -> None:
    """The command line's names and ``--set`` syntax, checked from the registry index before
    anything heavy is imported (an unknown name costs no torch import)."""
    from clbench import config as cfg
    from clbench.registry import METHODS, expand_sequence

    METHODS.require(method)
    expand_sequence(seq, load=False)
    cfg.parse_overrides(overrides)


def _cmd_run(args: argparse.Namespace) -> int:
    _check_names(args.method, args.seq, args.overrides)
    from clbench.protocol import RunRequest, execute, resolve

    _one_line_warnings()
    req = RunRequest(
        method=args.method, seq=args.seq, seed=args.seed, out=args.out, overrides=args.overrides,
        task_aware=args.task_aware, resume=args.resume, force=args.force, record=args.record,
    )
    run = resolve(req)
    from clbench.ui import RichReporter, print_summary

    reporter = RichReporter(enabled=not args.quiet)
    try:
        with reporter:
            result = execute(run, reporter)
    except KeyboardInterrupt:
        sys.stderr.write(f"clbench: interrupted; finished tasks are checkpointed. Resume with:\n  {resume_command(args)}\n")
        return 130
    print_summary(result)
    return 0


def resume_command(args: argparse.Namespace) -> str:
    """The command that continues the interrupted run ``args`` describe: every flag that makes
    the run (and how it is shown) as given, ``--force`` turned into ``--resume``."""
    import shlex

    words = ["clbench", "run", "--method", args.method, "--seq", args.seq, "--seed", str(args.seed), "--out", str(args.out)]
    for item in args.overrides:
        words += ["--set", item]
    words += ["--task-aware"] * args.task_aware + ["--quiet"] * args.quiet + ([] if args.record else ["--no-record"])
    return shlex.join([*words, "--resume"])


def _cmd_list() -> int:
    from clbench.registry import METHODS, SEQUENCES, TASKS

    for title, registry in (("tasks", TASKS), ("sequences", SEQUENCES), ("methods", METHODS)):
        print(f"{title}:")
        for entry in registry.listing():
            if entry.broken:
                print(f"  {entry.name:<16} broken: {entry.broken} [{entry.source}]")
            else:
                extra = f" -> {','.join(entry.value)}" if title == "sequences" else ""
                source = "" if entry.source == "clbench" else f" [{entry.source}]"
                print(f"  {entry.name:<16} {entry.description}{extra}{source}")
    for registry in (TASKS, SEQUENCES, METHODS):
        for line in registry.clashes():
            print(f"clbench: warning: {line}", file=sys.stderr)
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    """Each settable key with its type, default, bounds and help: what ``--set`` accepts."""
    from clbench import config as cfg
    from clbench.registry import METHODS, TASKS, make_task

    groups = [(f"method {args.method}", "", METHODS.get(args.method).Config)]
    if args.task is not None:
        from clbench import teachers

        task = make_task(args.task)
        groups.append((f"task {args.task}", "task.", TASKS.get(args.task).Config))
        if "teacher_data" in task.provides:
            groups.append((f"teacher of {args.task}", "teacher.", teachers.config_for(task)))
        groups.append(("protocol", "protocol.", cfg.ProtocolConfig))
    for title, prefix, cls in groups:
        print(f"{title}:")
        for k in cfg.describe(cls, prefix):
            print(f"  {k.key}={k.default}  [{k.type}; {k.bounds}]  {k.help}")
    return 0


def _cmd_teacher(args: argparse.Namespace) -> int:
    import dataclasses

    from clbench import config as cfg
    from clbench import data as datamod
    from clbench import teachers
    from clbench.registry import TASKS, make_task

    _one_line_warnings()
    overrides = cfg.parse_overrides(args.overrides)
    for ov in overrides:
        if ov.namespace not in ("task", "teacher") or ov.task is not None:
            raise ClbenchError(f"clbench teacher takes task.KEY=VALUE and teacher.KEY=VALUE, got {ov.key!r}")
    task_cls = TASKS.get(args.task)
    task = make_task(args.task, cfg.apply(task_cls.Config(), overrides, "task", None, f"task {args.task}"))
    base = teachers.config_for(task)
    if args.algo is not None:
        if not hasattr(base, "algo"):
            raise ClbenchError(f"the teacher of {args.task!r} has no algorithm choice")
        base = dataclasses.replace(base, algo=args.algo)
    teacher = cfg.apply(base, overrides, "teacher", None, f"teacher of {args.task}")
    if args.regenerate:
        key = teachers.key_for(task, teacher)
        dataset = teachers.generate_gated(task, teacher)
        datamod.store(key, task.name, dataset)
        resolved = teachers.Resolved(dataset, "generated", key)
    else:
        resolved = teachers.resolve(task, teacher)
    meta = resolved.dataset.metadata
    print(f"{args.task}: {resolved.dataset.n_pairs} pairs, {resolved.source} dataset, key {resolved.key}, sha256 {meta.get('sha256')}")
    print("  noisy success per condition: " + " ".join(f"{v:.2f}" for v in teachers.success_per_condition(resolved.dataset)))
    for k in ("algorithm", "seed", "nominal_success_per_condition", "teacher_success", "nominal_success", "expert_test_success", "teacher_test_success", "wall_time_s"):
        if k in meta:
            print(f"  {k}: {meta[k]}")
    if meta.get("global_policy"):
        print(f"  global_policy_test_success: {meta['global_policy']['test_success_rate']}")
    shipped = teachers.shipped_manifest(task.name)
    if resolved.source != "shipped" and shipped is not None:
        same = "same key" if shipped["key"] == resolved.key else "another key (its teacher or task config differs)"
        print(f"  shipped dataset ({same}): noisy success per condition "
              + " ".join(f"{v:.2f}" for v in shipped["success_per_condition"]) + f", sha256 {shipped['sha256']}")
    return 0


def _cmd_leaderboard(args: argparse.Namespace) -> int:

    from clbench import leaderboard as lb

    if args.board_command == "publish":
        for board, (added, n) in lb.publish_by_sequence(args.runs, args.dir, replace=args.replace).items():
            print(f"{board}: {added} new or replaced row(s), {n - added} already present")
        return 0
    if args.board_command == "summary":
        from clbench import summary

        if not args.readme.is_file():
            raise ClbenchError(f"{args.readme} is not a file")
        changed = summary.update(args.readme, args.dir)
        print(f"{args.readme}: results table {'rewritten' if changed else 'already current'}")
        return 0
    if args.board_command == "show":
        found = lb.boards(args.dir)
        if args.seq:
            stem = args.seq.replace(",", "-").replace("@", "_")
            if stem not in found:
                raise ClbenchError(f"no leaderboard for {args.seq!r} in {args.dir} (have: {', '.join(found) or 'none'})")
            found = {stem: found[stem]}
        if not found:
            raise ClbenchError(f"no leaderboard CSVs in {args.dir}")
        for stem, frame in found.items():
            print(f"## {stem}\n")
            print(lb.render_markdown(frame, robustness=args.robustness) if len(frame) else "(empty)\n")
        return 0
    md, page = lb.render(args.dir)
    print(f"wrote {md} and {page}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from clbench import sweep as sw

    if args.workers < 1:
        raise ClbenchError(f"--workers must be >= 1, got {args.workers}")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if not methods:
        raise ClbenchError("--methods is empty")
    spec = sw.SweepSpec(methods=methods, sequences=tuple(args.seq), seeds=sw.parse_seeds(args.seeds), out=args.out,
                        overrides=tuple(args.overrides), vary=tuple(args.vary), task_aware=args.task_aware)
    requests = sw.jobs(spec)
    with Progress() as progress:
        bar = progress.add_task(f"sweep ({args.executor}, {args.workers} workers)", total=len(requests))

        def done(r: sw.JobResult) -> None:
            progress.advance(bar)
            state = "skipped (finished)" if r.skipped else f"{r.seconds:.1f}s"
            progress.console.print(f"{r.request.method} {r.request.seq} seed {r.request.seed}: {r.average_success:.3f} [{state}]")

        results = sw.sweep(spec, args.executor, args.workers, args.ray_address, done, requests)
    print(f"{len(results)} runs; leaderboards in {args.out / 'leaderboards'}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from clbench import sweep as sw
    from clbench.reproduce import reproduce

    _one_line_warnings()
    if args.workers < 1:
        raise ClbenchError(f"--workers must be >= 1, got {args.workers}")
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else None

    def done(r: sw.JobResult) -> None:
        state = "reused" if r.skipped else f"{r.seconds:.1f}s"
        print(f"{r.request.method} {r.request.seq} seed {r.request.seed}: average success {r.average_success:.3f} [{state}]", flush=True)

    report = reproduce(args.target, None if args.seeds is None else sw.parse_seeds(args.seeds), args.runs, args.leaderboards, tuple(args.overrides), methods,
                       args.executor, args.workers, done, replace=args.replace,
                       sequences=tuple(args.seq) if args.seq else None)
    print(report.read_text())
    print(f"wrote {report}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from clbench.robustness import evaluate, parse_perturbations

    perturb = parse_perturbations(args.perturb)
    out = evaluate(args.run, perturb, args.after_task, message=print, force=args.force)
    print(f"wrote {out}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    import os
    import shutil
    import subprocess

    rrd = args.run / "recording.rrd" if args.run.is_dir() else args.run
    if not rrd.exists():
        raise ClbenchError(f"no recording at {rrd} (run with --record)")
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    viewer = shutil.which("rerun")
    if has_display and viewer:
        subprocess.Popen([viewer, str(rrd)])
        print(f"opened {rrd} in the rerun viewer")
    else:
        print(f"no display here; copy {rrd} to a machine with one and run: rerun {rrd.name}")
        print("(or: pip install rerun-sdk==0.41.0, then `rerun recording.rrd`)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
