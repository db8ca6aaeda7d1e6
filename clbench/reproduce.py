"""``clbench reproduce TARGET``: the seed papers' tables, from our code on our tasks.

A target is a set of runs (method x sequence x seeds, with the paper's settings) and a report
that puts our numbers — mean and 90 % bootstrap CI across seeds — beside the paper's.  Runs go
to ``<runs>/reproduce/`` and are ordinary run dirs, so a repeated call skips finished runs and
resumes broken ones; targets that share runs (PGPL's Tables I and II) share them.  Each target
publishes its runs to ``<leaderboards>/<sequence>.csv`` and writes ``<leaderboards>/<target>.md``.
Only ``reproduce`` writes the CSVs under ``leaderboards/``.  ``--set`` values are passed to every
run; a report made with any of them says so at the top, because it is then not the paper's
budget.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clbench import leaderboard as lb
from clbench import metrics, summary, teachers
from clbench.atomic import atomic_write_text
from clbench.errors import ClbenchError, did_you_mean
from clbench.sweep import SweepSpec, jobs, sweep


@dataclass(frozen=True)
class RunGroup:
    method: str
    sequence: str
    overrides: tuple[str, ...] = ()
    label: str = ""  # shown in reports (default: the method name)
    task_aware: bool = False  # hand the method the true task id (PackNet cannot infer it)

    @property
    def name(self) -> str:
        return self.label or self.method


@dataclass(frozen=True)
class Target:
    name: str
    description: str
    groups: tuple[RunGroup, ...]
    report: Callable[[Target, dict[str, list[Path]], dict[str, Any]], str]
    paper: dict[str, Any] = field(default_factory=dict)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)  # the default budget; --seeds overrides it
    publish: bool = True  # False for selection sweeps: validation runs are not leaderboard rows
    note: str = ""  # printed under the title: how a method's defaults differ from the paper's
    # the report itself names the sequences a --seq call leaves out, so that call keeps its name
    names_what_it_leaves_out: bool = False


def _fmt(values: list[float], scale: float = 1.0, digits: int = 3) -> str:
    if not values:
        return "n/a"
    mean, lo, hi = metrics.bootstrap_ci(np.asarray(values, float) * scale)
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _metrics(dirs: list[Path]) -> list[dict[str, Any]]:
    return [json.loads((d / "metrics.json").read_text()) for d in dirs]


def _grids(dirs: list[Path]) -> list[pd.DataFrame]:
    return [pd.read_csv(d / "grids.csv", keep_default_na=False, na_values=[""]) for d in dirs]


# -- PGPL paper -------------------------------------------------------------------------------
def _pgpl_table2(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    lines = [
        "| method | seeds | peg success after door (%) | door success (%) | peg forgetting (%) | task-ID accuracy | paper peg / door (%) |",
        "|---|---|---|---|---|---|---|",
    ]
    for group in target.groups:
        ms = _metrics(runs[group.name])
        peg = [m["final_success_per_task"][0] for m in ms]
        door = [m["final_success_per_task"][1] for m in ms]
        forget = [m["forgetting_per_task"][0] for m in ms]
        tid = [m["task_id_accuracy"] for m in ms if m.get("task_id_accuracy") is not None]
        paper = target.paper.get(group.name, "forgets peg (no number given)")
        lines.append(
            f"| {group.name} | {len(ms)} | {_fmt(peg, 100, 1)} | {_fmt(door, 100, 1)} | {_fmt(forget, 100, 1)} "
            f"| {_fmt(tid) if tid else 'n/a (single network)'} | {paper} |"
        )
    return "\n".join(lines)


def _pgpl_table1(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """Reconstruction loss of each task's probe under the frozen VAE, beside the stored losses."""
    import torch

    from clbench.evaluation import probe
    from clbench.protocol import load_method, resolve_run_dir

    rows = []
    for d in runs["pgpl"]:
        resolved = resolve_run_dir(d)
        method = load_method(d)
        tasks, config = resolved.tasks, resolved.config
        with torch.no_grad():
            for j, task in enumerate(tasks):
                p = probe(task, resolved.protocol.probe_rollouts, resolved.protocol.probe_steps, resolved.spec.state_dim)
                loss = method.probe_loss(p, j)  # under the evaluated task's own input statistics
                rows.append({"seed": config["seed"], "task": task.name, "probe_loss": loss,
                             **{f"stored_{t.name}": method.rec_losses[i] for i, t in enumerate(tasks)},
                             "inferred": config["sequence"][method.infer_task(p, list(range(len(tasks))))]})
    frame = pd.DataFrame(rows)
    lines = ["| evaluated task | probe reconstruction loss (5 trajectories) | " + " | ".join(f"stored loss of {c[7:]}" for c in frame.columns if c.startswith("stored_")) + " | inferred correctly |",
             "|---|---|" + "---|" * sum(c.startswith("stored_") for c in frame.columns) + "---|"]
    for task, sub in frame.groupby("task", sort=False):
        stored = " | ".join(_fmt(list(sub[c])) for c in frame.columns if c.startswith("stored_"))
        lines.append(f"| {task} | {_fmt(list(sub['probe_loss']))} | {stored} | {int((sub['inferred'] == task).sum())}/{len(sub)} |")
    tid = [m["task_id_accuracy"] for m in _metrics(runs["pgpl"]) if m.get("task_id_accuracy") is not None]
    lines.append("")
    lines.append(f"Task-ID accuracy over all evaluations of the protocol: {_fmt(tid)} (paper: door matched with an average reconstruction loss of 2.34).")
    curves = [pd.read_csv(d / "curves.csv") for d in runs["pgpl"]]
    series = [c[c["name"].str.startswith("eval/success/")] for c in curves]
    if any(len(s) for s in series):
        lines.append("")
        lines.append("Figure 7 series (success on each task during the second task's training, peg head held), mean over seeds:")
        allc = pd.concat([s.assign(seed=k) for k, s in enumerate(series)])
        table = allc.groupby(["task", "name", "step"])["value"].mean().unstack("name")
        lines.append("")
        lines += ["```", table.to_string(float_format=lambda v: f"{v:.3f}"), "```"]
    return "\n".join(lines)


# Figure 7's series is recorded in the Table II runs too (evaluation draws no random numbers, so
# it changes no result), which lets Tables I and II share their PGPL runs.
PGPL_FIG7 = ("protocol.curve_every=10",)
# The baselines' settings in pgpl-table2: the pgpl-sweep target's selections (see its report).
PGPL_BASELINES: dict[str, tuple[str, ...]] = {"ewc": ("ewc_lambda=10",), "imm": ("merge=mode", "alpha=0.75")}
EWC_LAMBDAS = (10.0, 100.0, 1000.0, 10000.0)
IMM_ALPHAS = (0.25, 0.5, 0.75)


def _sweep_groups() -> tuple[RunGroup, ...]:
    """EWC's lambda and IMM's alpha (mean and mode) on peg,door, judged on validation offsets."""
    val = "protocol.eval_set=validation"
    ewc = tuple(RunGroup("ewc", "peg,door", (val, f"ewc_lambda={v:g}"), f"ewc lambda={v:g}") for v in EWC_LAMBDAS)
    imm = tuple(RunGroup("imm", "peg,door", (val, f"merge={m}", f"alpha={a:g}"), f"imm {m} alpha={a:g}") for m in ("mean", "mode") for a in IMM_ALPHAS)
    return ewc + imm


def _pgpl_sweep(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """The selection table: final success on the validation offsets (no test point among them)."""
    lines = ["| setting | seeds | peg (validation) | door (validation) | average (selection score) | peg forgetting |", "|---|---|---|---|---|---|"]
    best: dict[str, tuple[float, str]] = {}
    for group in target.groups:
        ms = _metrics(runs[group.name])
        peg = [m["final_success_per_task"][0] for m in ms]
        door = [m["final_success_per_task"][1] for m in ms]
        avg = [(a + b) / 2 for a, b in zip(peg, door)]
        forget = [m["forgetting_per_task"][0] for m in ms]
        lines.append(f"| {group.name} | {len(ms)} | {_fmt(peg)} | {_fmt(door)} | {_fmt(avg)} | {_fmt(forget)} |")
        score = float(np.mean(avg))
        if group.method not in best or score > best[group.method][0]:
            best[group.method] = (score, " ".join(o for o in group.overrides if not o.startswith("protocol.")))
    lines.append("")
    lines += [f"Selected for {m}: `{setting}` (mean validation average {score:.3f})." for m, (score, setting) in best.items()]
    lines.append("")
    lines.append("pgpl-table2 runs EWC and IMM with the settings in `PGPL_BASELINES` (clbench/reproduce.py), which are the selections above as last measured; rerun this target to check them.")
    return "\n".join(lines)


# -- the standard CL baselines ---------------------------------------------------------------
# Each baseline's main hyper-parameter and the values the selection target tries, on validation
# conditions; EWC and IMM are selected on peg,door by pgpl-sweep and on the pendulum here.
BASELINE_GRID: dict[str, tuple[str, tuple[float, ...]]] = {
    "l2": ("l2_lambda", (0.1, 1.0, 10.0)),
    "si": ("si_c", (0.01, 0.1, 1.0)),
    "mas": ("mas_lambda", (0.1, 1.0, 10.0)),
    "lwf": ("lwf_alpha", (1.0, 0.25, 4.0)),  # the paper's value first: it wins a tie
    "er": ("memory_per_task", (50, 200, 1000)),
    "agem": ("memory_per_task", (50, 200, 1000)),
    "packnet": ("prune", (0.25, 0.5, 0.75)),
}
BASELINE_SEQUENCES = ("peg,door", "pendulum")
AWARE = frozenset({"packnet", "lwf"})  # per-task masks or heads: they act through the true task id
# The settings the baseline boards run, per (method, sequence): baselines-sweep's selections as
# last measured (its report); rerun that target to check them.
BASELINE_SETTINGS: dict[tuple[str, str], tuple[str, ...]] = {
    ("ewc", "peg,door"): PGPL_BASELINES["ewc"], ("imm", "peg,door"): PGPL_BASELINES["imm"],
    ("pgpl", "peg,door"): PGPL_FIG7,  # pgpl-table2's runs, shared
    ("l2", "peg,door"): ("l2_lambda=0.1",), ("si", "peg,door"): ("si_c=1",), ("mas", "peg,door"): ("mas_lambda=1",),
    ("lwf", "peg,door"): ("lwf_alpha=1",), ("er", "peg,door"): ("memory_per_task=1000",),
    ("agem", "peg,door"): ("memory_per_task=1000",), ("packnet", "peg,door"): ("prune=0.5",),
    ("l2", "pendulum"): ("l2_lambda=0.1",), ("si", "pendulum"): ("si_c=0.01",), ("mas", "pendulum"): ("mas_lambda=1",),
    ("lwf", "pendulum"): ("lwf_alpha=4",), ("er", "pendulum"): ("memory_per_task=200",),
    ("agem", "pendulum"): ("memory_per_task=1000",), ("packnet", "pendulum"): ("prune=0.75",),
    ("ewc", "pendulum"): ("ewc_lambda=10",), ("imm", "pendulum"): ("merge=mode", "alpha=0.75"),
}


def _baseline_sweep_groups() -> tuple[RunGroup, ...]:
    val = "protocol.eval_set=validation"
    groups = []
    for seq in BASELINE_SEQUENCES:
        grid = dict(BASELINE_GRID)
        if seq != "peg,door":  # peg,door's EWC and IMM come from pgpl-sweep
            grid["ewc"] = ("ewc_lambda", EWC_LAMBDAS)
        for method, (key, values) in grid.items():
            groups += [RunGroup(method, seq, (val, f"{key}={v:g}"), f"{method} {key}={v:g} on {seq}", method in AWARE) for v in values]
        if seq != "peg,door":
            groups += [RunGroup("imm", seq, (val, f"merge={m}", f"alpha={a:g}"), f"imm merge={m} alpha={a:g} on {seq}")
                       for m in ("mean", "mode") for a in IMM_ALPHAS]
    return tuple(groups)


def _selection(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """Per sequence, each setting's final success on the validation conditions averaged over the
    tasks (the selection score), and the best setting of each method."""
    lines = ["| sequence | setting | seeds | average final success (validation) | per task | forgetting |", "|---|---|---|---|---|---|"]
    best: dict[tuple[str, str], tuple[float, str]] = {}
    for group in target.groups:
        ms = _metrics(runs[group.name])
        avg = [float(np.mean(m["final_success_per_task"])) for m in ms]
        per_task = " / ".join(f"{v:.2f}" for v in np.mean([m["final_success_per_task"] for m in ms], axis=0))
        forget = [m["forgetting"] for m in ms if m["forgetting"] is not None]
        setting = " ".join(o for o in group.overrides if not o.startswith("protocol."))
        lines.append(f"| {group.sequence} | {group.method} `{setting}` | {len(ms)} | {_fmt(avg)} | {per_task} | {_fmt(forget)} |")
        score, key = float(np.mean(avg)), (group.method, group.sequence)
        if key not in best or score > best[key][0]:
            best[key] = (score, setting)
    lines.append("")
    lines += [f"Selected for {m} on {seq}: `{setting}` (mean validation average {score:.3f})." for (m, seq), (score, setting) in best.items()]
    lines.append("")
    lines.append("The highest mean wins; a tie goes to the value listed first. The baseline boards run the settings in "
                 "`BASELINE_SETTINGS` (clbench/reproduce.py), which are these selections as last measured.")
    return "\n".join(lines)


def _baselines_report(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """Every continual method on one sequence: final success per task, average, forgetting and
    task-ID accuracy, mean and CI across seeds; the multitask upper bound labelled as such."""
    first = _metrics(runs[target.groups[0].name])[0]
    tasks = list(first["sequence"])
    lines = ["| method | setting | average final success | " + " | ".join(tasks) + " | forgetting | max forgetting | task-ID accuracy |",
             "|---|---|---|" + "---|" * len(tasks) + "---|---|---|"]
    for group in target.groups:
        ms = _metrics(runs[group.name])
        label = f"{group.name} (upper bound)" if any(m.get("upper_bound") for m in ms) else group.name
        setting = " ".join(o for o in group.overrides if not o.startswith("protocol.")) or "defaults"
        setting += " (task-aware)" if group.task_aware else ""
        cells = [_fmt([m["final_success_per_task"][j] for m in ms]) for j in range(len(tasks))]
        tid = [m["task_id_accuracy"] for m in ms if m["task_id_accuracy"] is not None]
        lines.append(f"| {label} | {setting} | {_fmt([m['average_success'] for m in ms])} | " + " | ".join(cells)
                     + f" | {_fmt([m['forgetting'] for m in ms])} | {_fmt([m['max_forgetting'] for m in ms])} | {_fmt(tid)} |")
    lines.append("")
    lines.append("Settings: the validation selections of `baselines-sweep` (and `pgpl-sweep` for EWC and IMM on peg,door); "
                 "`packnet` and `lwf` are handed the task identity, every other method infers it or needs none.")
    return "\n".join(lines)


def _baseline_groups(seq: str) -> tuple[RunGroup, ...]:
    methods = ("finetune", "ewc", "imm", "pgpl", *BASELINE_GRID, "multitask")
    return tuple(RunGroup(m, seq, BASELINE_SETTINGS.get((m, seq), ()), task_aware=m in AWARE) for m in methods)


# -- validity: every task learnable alone, and the multitask bound of each sequence -------------
VALIDITY_SEQUENCES = ("peg,door", "peg4", "pendulum", "mw-peg-door", "rs-lift-door", "cw10")
LEARNABLE = 0.90  # the single-task clone's success a task needs before its forgetting means anything


def _validity_groups() -> tuple[RunGroup, ...]:
    """Per shipped sequence: finetune alone on each of its tasks (once per task), then multitask
    on the whole sequence."""
    from clbench.registry import expand_sequence

    groups, seen = [], set()
    for seq in VALIDITY_SEQUENCES:
        for task in expand_sequence(seq, load=False):
            if task not in seen:
                seen.add(task)
                groups.append(RunGroup("finetune", task, label=f"clone {task}"))
        groups.append(RunGroup("multitask", seq, label=f"multitask {seq}"))
    return tuple(groups)


def _teacher_record(run_dir: Path) -> dict[str, Any] | None:
    """The run's (first) task's teacher record in ``teachers.json``."""
    return next(iter(json.loads((run_dir / "teachers.json").read_text()).values()), None)


def _teacher_success(record: dict[str, Any] | None) -> tuple[float, int] | None:
    """The noisy success of a task's teacher rollouts (training conditions) and their number."""
    if not record or not record.get("success_per_condition"):
        return None
    rates = record["success_per_condition"]
    return float(np.mean(rates)), len(rates)


def _expert_test_success(task: str, record: dict[str, Any] | None) -> float | None:
    """The noise-free teacher's success on the task's test set, where the shipped dataset the run
    learned from records it (the pendulum's expert and the scripted experts do; GPS controllers
    are tied to their training conditions and cannot be run at test conditions)."""
    manifest = teachers.shipped_manifest(task)
    if not record or manifest is None or manifest.get("key") != record.get("key"):
        return None
    value = manifest.get("expert_test_success", manifest.get("teacher_test_success"))
    return None if value is None else float(value)


def _learnable(diag: list[float], expert: float | None, episodes: int) -> str:
    """``yes`` at ``LEARNABLE``; where the teacher itself is not shown to reach it (the lower end
    of its 95 % Wilson interval on the test set is below), ``within the teacher's`` if the clone's
    mean reaches that lower end: a clone is not asked to beat its teacher."""
    if np.mean(diag) >= LEARNABLE:
        return "yes"
    if expert is not None:
        lo, _ = metrics.wilson_interval(round(expert * episodes), episodes)
        if lo < LEARNABLE and np.mean(diag) >= lo:
            return "within the teacher's"
    return "**no**"


def _validity(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """Per sequence: each task's teacher, its single-task clone right after learning it (mean and
    bootstrap CI across seeds, Wilson interval of the pooled test episodes) and whether it reaches
    ``LEARNABLE``; then the multitask bound's final success on the whole sequence."""
    lines = []
    by_seq: dict[str, list[RunGroup]] = {}
    for g in target.groups:
        if g.method == "multitask":
            by_seq.setdefault(g.sequence, []).append(g)
    clones = {g.sequence: g for g in target.groups if g.method == "finetune"}
    from clbench.registry import expand_sequence

    for seq in VALIDITY_SEQUENCES:
        tasks = [t for t in expand_sequence(seq, load=False) if t in clones]
        if not tasks and seq not in by_seq:
            continue
        lines += [f"### {seq}", "", "| task | teacher noisy success (training conditions) | noise-free teacher on the test set "
                  "| clone success right after learning it alone | pooled episodes, 95 % Wilson | learnable (>= 0.90) "
                  "| multitask bound, final success |", "|---|---|---|---|---|---|---|"]
        bound = {}
        for g in by_seq.get(seq, []):
            ms = _metrics(runs[g.name])
            for j, t in enumerate(ms[0]["sequence"]):
                bound[t] = _fmt([m["final_success_per_task"][j] for m in ms])
            bound["average"] = _fmt([m["average_success"] for m in ms])
        for t in tasks:
            dirs = runs[clones[t].name]
            ms = _metrics(dirs)
            diag = [m["R"][1][0] for m in ms]  # after learning it, on its own test set
            n = [m["episodes_per_task"][0] for m in ms]
            lo, hi = metrics.wilson_interval(float(sum(r * k for r, k in zip(diag, n))), int(sum(n)))
            record = _teacher_record(dirs[0])
            teacher = _teacher_success(record)
            shown = f"{teacher[0]:.3f} ({teacher[1]} condition{'s' if teacher[1] != 1 else ''})" if teacher else "n/a"
            expert = _expert_test_success(t, record)
            ok = _learnable(diag, expert, n[0])
            lines.append(f"| {t} | {shown} | {'n/a' if expert is None else f'{expert:.3f}'} | {_fmt(diag)} "
                         f"| {int(sum(n))} [{lo:.3f}, {hi:.3f}] | {ok} | {bound.get(t, 'n/a')} |")
        if "average" in bound:
            lines.append(f"| average | | | | | | {bound['average']} |")
        lines.append("")
    missing = [seq for seq in VALIDITY_SEQUENCES if seq not in by_seq]
    if missing:
        lines += [f"Not in this report: {', '.join(missing)} (run `clbench reproduce tasks --seq SEQ` for them).", ""]
    lines.append("The clone is `finetune` with its defaults, trained on the task alone and evaluated on the task's test set "
                 "right after; a task below 0.90 there cannot show forgetting, unless its teacher is not shown to reach "
                 "0.90 either (noise-free, on the same test set, the lower end of its 95 % Wilson interval below 0.90; n/a "
                 "where the teacher's controllers are tied to the training conditions) and the clone reaches that lower end. The multitask "
                 "bound trains one network jointly on the teacher data of every task of the sequence (task-agnostic, like the continual methods).")
    return "\n".join(lines)


# -- SMT-GPS paper ----------------------------------------------------------------------------
def _per_task_last_row(dirs: list[Path]) -> pd.DataFrame:
    frames = []
    for k, g in enumerate(_grids(dirs)):
        last = g["after_task"].iloc[-1]
        frames.append(g[g["after_task"] == last].assign(seed=k))
    return pd.concat(frames)


def _smtgps_table2(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    lines = ["| task | " + " | ".join(f"{g.name} average cost | {g.name} final position (rad) | {g.name} success" for g in target.groups) + " | paper DDPG cost / pos | paper SMT-GPS cost / pos |",
             "|---|" + "---|---|---|" * len(target.groups) + "---|---|"]
    per = {g.name: _per_task_last_row(runs[g.name]) for g in target.groups}
    tasks = list(dict.fromkeys(per[target.groups[0].name]["eval_task"]))
    for k, task in enumerate(tasks):
        cells = []
        for g in target.groups:
            sub = per[g.name][per[g.name]["eval_task"] == task]
            by_seed = sub.groupby("seed")
            cells += [_fmt(list(-by_seed["return"].mean()), digits=1), _fmt(list(by_seed["score"].mean()), digits=4), _fmt(list(by_seed["success"].mean()))]
        pd_ = target.paper["ddpg"][k]
        ps = target.paper["smt_gps"][k]
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {pd_[0]} / {pd_[1]} | {ps[0]} / {ps[1]} |")
    lines.append("")
    lines.append("Our average cost is the sum of the task's step cost over the 100 steps (our cost weights, see the pendulum task's docstring), over each task's test starts (50 at the default budget); the paper's 'average loss' is on its own (unstated) scale and sign, so compare the ordering, not the values. Final position is |theta_T| (rad).")
    return "\n".join(lines)


def _smtgps_table3(target: Target, runs: dict[str, list[Path]], info: dict[str, Any]) -> str:
    """Final-row distance, cost and success over all test positions; beside them each task's
    success right after learning it and the forgetting (after-learning minus final), which is
    what separates SMT-GPS from policy1.  Batch methods are labelled as the upper bound."""
    lines = ["| method | test positions | distance to target (m) | average cost | success rate | success right after learning each task | forgetting | paper distance | paper success |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g in target.groups:
        rows = _per_task_last_row(runs[g.name])
        by_seed = rows.groupby("seed")
        ms = _metrics(runs[g.name])
        diag = [float(np.mean(np.diag(np.asarray(m["R"], float)[1:]))) for m in ms]  # R: init row first
        forget = [float(np.mean(m["forgetting_per_task"])) for m in ms]
        label = f"{g.name} (batch upper bound)" if any(m.get("upper_bound") for m in ms) else g.name
        paper = target.paper.get(g.name, ("n/a", "n/a"))
        lines.append(
            f"| {label} | {int(by_seed.size().iloc[0])} | {_fmt(list(by_seed['score'].mean()), digits=4)} | {_fmt(list(-by_seed['return'].mean()), digits=1)} "
            f"| {_fmt(list(by_seed['success'].mean()))} | {_fmt(diag)} | {_fmt(forget)} | {paper[0]} | {paper[1]} |"
        )
    return "\n".join(lines)


#: SMT-GPS trains each peg@k at its single offset k (the task's default is its quarter's corners)
SMTGPS_OFFSETS = ("task.train_offsets=paper",)

TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target(
            "pgpl-table2", "PGPL paper Table II: PGPL, finetune, EWC, IMM learning peg then door",
            (RunGroup("pgpl", "peg,door", PGPL_FIG7), RunGroup("finetune", "peg,door"),
             RunGroup("ewc", "peg,door", PGPL_BASELINES["ewc"]), RunGroup("imm", "peg,door", PGPL_BASELINES["imm"])),
            _pgpl_table2, {"pgpl": "96.29 / 95.87"},
        ),
        Target(
            "pgpl-sweep", "EWC lambda and IMM alpha for PGPL Table II, selected on validation offsets (in no test set)",
            _sweep_groups(), _pgpl_sweep, seeds=(0, 1), publish=False,
        ),
        Target(
            "pgpl-table1", "PGPL paper Table I and Figure 7: task identity from reconstruction loss",
            (RunGroup("pgpl", "peg,door", PGPL_FIG7),),
            _pgpl_table1,
        ),
        Target(
            "smtgps-table2", "SMT-GPS paper Table II: DDPG and SMT-GPS on the 4 pendulum tasks, 50 evaluations each",
            (RunGroup("ddpg", "pendulum"), RunGroup("smt_gps", "pendulum")),
            _smtgps_table2,
            {"ddpg": [(-267.7, 0.0257), (-440.1, 0.0251), (-639.4, 0.0246), (-866.2, 0.0243)],
             "smt_gps": [(-244.8, 0.0035), (-401.6, 0.0047), (-579.0, 0.0052), (-777.1, 0.0058)]},
            note=("`smt_gps` on the pendulum: local controllers started from the teacher's iLQR solution, MDGPS local "
                  "updates and Kronecker-factored Fisher terms (the last two chosen on validation starts; "
                  "the numbers: `docs/methods.md`); the paper's diagonal EWC: `--set fisher=diagonal`."),
        ),
        Target(
            "smtgps-table3", "SMT-GPS paper Table III: SMT-GPS and the batch MDGPS upper bound on peg4, 120 test positions",
            (RunGroup("smt_gps", "peg4", SMTGPS_OFFSETS), RunGroup("mdgps", "peg4", SMTGPS_OFFSETS)),
            _smtgps_table3, {"smt_gps": ("0.009096", "0.9667"), "mdgps": ("0.007466", "0.9833")},
            note=("Each task trains at SMT-GPS's single offset (`task.train_offsets=paper`; `peg@k` trains at its "
                  "quarter's 4 corners by default). The `mdgps` upper bound runs with clbench's defaults for it, not GPS's: on-policy samples, the "
                  "iterate chosen on the tasks' validation offsets (disjoint from these 120 positions), `kl_step` 0.25 "
                  "and S-step weight decay 0.05 (the validation numbers behind them: `docs/methods.md`). GPS's MDGPS: `--set sample_on_policy=false "
                  "--set policy_selection=last --set kl_step=1 --set sstep_weight_decay=0.005`. `smt_gps` runs Algorithm 2 "
                  "as written (`local_update=trajopt`) with Kronecker-factored Fisher terms (`fisher=kronecker`) and 8000 "
                  "Adam steps per fit; the paper's diagonal EWC: `--set fisher=diagonal`. On the peg both fit a global policy "
                  "that also reads t / T, with the task's declared input and torque scales (and no weight decay for "
                  "`smt_gps`): the peg's GPS cost holds the peg above the hole for a while, which the observation alone "
                  "cannot time; the paper's observation-only policy: "
                  "`--set policy_time=false --set sstep_inputs=first --set sstep_output=raw`. Every default was chosen on "
                  "the validation offsets."),
        ),
        Target(
            "smtgps-fig4", "SMT-GPS paper Figure 4: SMT-GPS against policy1 (no EWC penalty) on 280 peg positions",
            (RunGroup("smt_gps", "peg4", (*SMTGPS_OFFSETS, "task.n_test=70")),
             RunGroup("smt_gps", "peg4", (*SMTGPS_OFFSETS, "task.n_test=70", "ewc_weight=0"), "policy1")),
            _smtgps_table3,
            note=("Each task trains at SMT-GPS's single offset (`task.train_offsets=paper`). `smt_gps` with its defaults "
                  "(`local_update=trajopt`, `fisher=kronecker`, lambda 1, 8000 Adam steps per fit, "
                  "a global policy that reads t / T with declared input and torque scales); `policy1` is the "
                  "same with `ewc_weight=0`, no penalty."),
        ),
        Target(
            "baselines-sweep", "The baselines' main hyper-parameters on peg,door and the pendulum, selected on validation conditions",
            _baseline_sweep_groups(), _selection, seeds=(0, 1), publish=False,
        ),
        Target(
            "baselines-peg-door", "Every continual method on peg then door: the papers' methods and the standard baselines",
            _baseline_groups("peg,door"), _baselines_report,
        ),
        Target(
            "tasks", "Validity of every shipped task: its teacher, its single-task clone and each sequence's multitask bound",
            _validity_groups(), _validity, publish=False,  # its rows are not board rows
            names_what_it_leaves_out=True,
        ),
        Target(
            "baselines-pendulum", "Every continual method on the 4 pendulum tasks: the papers' methods and the standard baselines",
            _baseline_groups("pendulum"), _baselines_report,
        ),
    )
}


def report_name(target: str, methods: Any = None, sequences: tuple[str, ...] | None = None) -> str:
    """``<target>.md`` for a whole target; a call kept to some methods or sequences writes
    ``<target>.<filter>.md`` beside it, so it never overwrites the whole report with a part."""
    parts = [*(("seq-" + s) for s in sequences or ()), *(("methods-" + m) for m in sorted(methods or ()))]
    if not parts:
        return f"{target}.md"
    return f"{target}." + "_".join(re.sub(r"[^A-Za-z0-9@-]+", "-", p) for p in parts) + ".md"


def _commits(by_group: dict[str, list[Path]]) -> str:
    """The commits the runs were made by (from versions.json): one, or each with its number of runs."""
    counts: dict[str, int] = {}
    for paths in by_group.values():
        for p in paths:
            made = json.loads((p / "versions.json").read_text())
            commit = str(made.get("git_commit"))[:7] + (" modified" if made.get("git_modified") else "")
            counts[commit] = counts.get(commit, 0) + 1
    if len(counts) <= 1:
        return next(iter(counts), "unknown")
    return ", ".join(f"{c} ({n} runs)" for c, n in counts.items())


def _phase_seconds(by_group: dict[str, list[Path]]) -> str:
    """The runs' own time by phase (``timing.json``), summed over the runs: what the target costs
    from empty run directories on one worker, whatever this call reused."""
    total: dict[str, float] = {}
    for paths in by_group.values():
        for p in paths:
            for phase in json.loads((p / "timing.json").read_text())["phases"]:
                total[phase["phase"]] = total.get(phase["phase"], 0.0) + float(phase["seconds"])
    shown = ", ".join(f"{name} {total[key]:.0f} s" for key, name in (("teacher", "teacher data"), ("learn", "learning"),
                                                                    ("eval", "evaluation")) if key in total)
    return f"Their own time, summed over the runs: {shown}." if shown else ""


def get_target(name: str) -> Target:
    if name not in TARGETS:
        raise ClbenchError(f"unknown reproduction target {name!r}{did_you_mean(name, TARGETS)}; known: {', '.join(TARGETS)}")
    return TARGETS[name]


def reproduce(
    name: str, seeds: tuple[int, ...] | None = None, runs_root: Path = Path("runs"), boards: Path = Path("leaderboards"),
    overrides: tuple[str, ...] = (), methods: tuple[str, ...] | None = None, executor: str = "local", workers: int = 1,
    on_done: Callable[[Any], None] = lambda r: None, replace: bool = False, sequences: tuple[str, ...] | None = None,
) -> Path:
    """Run (or reuse) a target's runs, publish them and write its report; ``methods`` and
    ``sequences`` keep only the runs of those methods and of tasks within those sequences."""
    from clbench.registry import expand_sequence

    target = get_target(name)
    seeds = target.seeds if seeds is None else seeds
    within = {t for s in sequences for t in expand_sequence(s, load=False)} if sequences else None
    groups = [g for g in target.groups if (methods is None or g.method in methods or g.name in methods)
              and (within is None or set(expand_sequence(g.sequence, load=False)) <= within)]
    if not groups:
        raise ClbenchError(f"--methods and --seq leave no runs of {name} (it has {', '.join(g.name for g in target.groups)})")
    out = Path(runs_root) / "reproduce"
    specs = [SweepSpec(methods=(g.method,), sequences=(g.sequence,), seeds=seeds, out=out, overrides=(*g.overrides, *overrides),
                       task_aware=g.task_aware) for g in groups]
    all_jobs = [jobs(s) for s in specs]  # validates everything before any run starts
    t0 = time.perf_counter()
    results = sweep(specs[0], executor, workers, None, on_done, [req for js in all_jobs for req in js])  # one pool for all groups
    by_group: dict[str, list[Path]] = {}
    for g, js in zip(groups, all_jobs):
        by_group[g.name] = sorted(Path(r.path) for r in results if r.request in js)
        if target.publish:
            lb.publish_by_sequence(by_group[g.name], Path(boards), replace=replace)
    seconds = time.perf_counter() - t0
    shown = dataclasses.replace(target, groups=tuple(groups), seeds=seeds)
    body = target.report(shown, by_group, {})
    header = [f"# {target.name}: {target.description}", ""]
    if target.note and any(g.method in target.note for g in groups):
        header += [target.note, ""]
    if overrides:
        header += [f"**Not the paper's budget**: run with `--set {' --set '.join(overrides)}`.", ""]
    header += [f"Seeds: {', '.join(map(str, seeds))}. Mean and 90 % bootstrap CI across seeds. Wall time of this call: {seconds:.0f} s (finished runs are reused).",
               "", f"Runs made by clbench commit {_commits(by_group)}. {_phase_seconds(by_group)}", "", ""]
    report = Path(boards) / report_name(target.name, methods, None if target.names_what_it_leaves_out else sequences)
    atomic_write_text(report, "\n".join(header) + body + "\n")
    readme = Path(boards).resolve().parent / "README.md"  # the checkout's README, when reproducing into it
    if readme.is_file() and summary.BEGIN in readme.read_text():
        summary.update(readme, Path(boards))
    return report
