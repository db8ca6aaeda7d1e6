"""Terminal output of a run: a rich progress bar per task and the final summary."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from clbench.protocol import Reporter, RunResult


class RichReporter(Reporter):
    def __init__(self, enabled: bool = True) -> None:
        self.console = Console(stderr=True)
        self.enabled = enabled
        self._progress = Progress(
            TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
            TimeElapsedColumn(), console=self.console, disable=not enabled,
        )
        self._bar: Any = None

    def __enter__(self) -> RichReporter:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._progress.__exit__(*exc)

    def task_started(self, index: int, name: str, n_tasks: int) -> None:
        self._bar = self._progress.add_task(f"task {index + 1}/{n_tasks} {name}", total=None)

    def progress(self, done: int, total: int) -> None:
        if self._bar is not None:
            self._progress.update(self._bar, completed=done, total=total)

    def task_finished(self, index: int, name: str, row: list[float], seconds: float) -> None:
        if self._bar is not None:
            self._progress.update(self._bar, description=f"task {index + 1} {name} done in {seconds:.1f}s")

    def message(self, text: str) -> None:
        """A stage line, shown unless ``--quiet``; a warning (a run whose numbers depend on this
        machine's data, outputs rebuilt) is shown always."""
        if self.enabled or text.startswith("warning:"):
            self._progress.console.print(text, markup=False, highlight=False, soft_wrap=True)


def print_summary(result: RunResult) -> None:
    console = Console()
    table = Table(title=f"R (success) - {result.metrics['method']} on {','.join(result.task_names)}")
    table.add_column("after")
    for name in result.task_names:
        table.add_column(name, justify="right")
    for label, row in zip(["init", *result.task_names], result.R):
        table.add_row(label, *(f"{v:.3f}" for v in row))
    console.print(table)
    m = result.metrics

    def num(key: str) -> str:  # null for one task (forgetting, transfer) or no inference
        return "n/a" if m.get(key) is None else f"{m[key]:.3f}"

    ci = m.get("average_success_ci95")  # the interval of the average itself (metrics.average_success_interval)
    interval = f" (95 % CI [{ci[0]:.3f}, {ci[1]:.3f}])" if ci else ""
    console.print(
        f"average success {num('average_success')}{interval}  forgetting {num('forgetting')}  "
        f"BWT {num('bwt')}  FWT {num('forward_transfer')}  task-ID accuracy {num('task_id_accuracy')}"
    )
    console.print(f"run dir: {result.path}")
