"""The rerun recording of a run (``recording.rrd``), written from the run's results.

It is built at the end from what the run dir already holds (curves, R, grids, task ids) plus
a few fresh rollouts of the final policy, so a resumed run records exactly what an unbroken
one does.  No rendering: the robot is logged as MuJoCo geom poses (capsules, boxes, cylinders,
spheres) over time, with the paths of the model's sites.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clbench.atomic import atomic_write_bytes
from clbench.errors import ClbenchError

ROLLOUT_POINTS = 3  # test points per task shown in 3D
ENCODE_TIMEOUT = 120.0  # seconds rerun may take to encode the recording in memory


def _quat_xyzw(xmat: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, xmat)
    return np.array([q[1], q[2], q[3], q[0]])


class _GeomLogger:
    """Logs the geoms of one MuJoCo model instance at each step of a rollout."""

    def __init__(self, rec: Any, base: str, model: Any) -> None:
        import mujoco

        self.rec, self.base, self.model = rec, base, model
        t = model.geom_type
        self.kinds = {
            "capsules": np.flatnonzero(t == mujoco.mjtGeom.mjGEOM_CAPSULE),
            "cylinders": np.flatnonzero(t == mujoco.mjtGeom.mjGEOM_CYLINDER),
            "boxes": np.flatnonzero(t == mujoco.mjtGeom.mjGEOM_BOX),
            "spheres": np.flatnonzero(t == mujoco.mjtGeom.mjGEOM_SPHERE),
        }
        self.paths: list[np.ndarray] = []

    def log(self, data: Any, static_world: bool) -> None:
        import rerun as rr

        m, size = self.model, self.model.geom_size
        moving = m.geom_bodyid != 0
        for kind, ids in self.kinds.items():
            ids = ids[moving[ids]] if not static_world else ids[~moving[ids]]
            if ids.size == 0:
                continue
            pos = data.geom_xpos[ids]
            quats = np.stack([_quat_xyzw(data.geom_xmat[i]) for i in ids])
            entity = f"{self.base}/{'world' if static_world else 'robot'}/{kind}"
            if kind == "capsules":
                axis = data.geom_xmat[ids].reshape(-1, 3, 3)[:, :, 2]
                start = pos - axis * size[ids, 1:2]
                arch = rr.Capsules3D(lengths=2 * size[ids, 1], radii=size[ids, 0], translations=start, quaternions=quats)
            elif kind == "cylinders":
                arch = rr.Cylinders3D(lengths=2 * size[ids, 1], radii=size[ids, 0], centers=pos, quaternions=quats)
            elif kind == "boxes":
                arch = rr.Boxes3D(half_sizes=size[ids], centers=pos, quaternions=quats)
            else:
                arch = rr.Ellipsoids3D(half_sizes=np.repeat(size[ids, :1], 3, axis=1), centers=pos)
            self.rec.log(entity, arch, static=static_world)
        if m.nsite:
            self.paths.append(np.array(data.site_xpos))


def _grid_tensor(rows: pd.DataFrame) -> np.ndarray:
    """Success as a (ny, nx) array when the conditions form a regular 2-D grid, else (n,)."""
    cols = [c for c in rows.columns if c.startswith("cond_") and rows[c].notna().all()]
    success = rows["success"].astype(float).to_numpy()
    if len(cols) == 2:
        xs, ys = np.unique(rows[cols[0]].round(9)), np.unique(rows[cols[1]].round(9))
        if xs.size * ys.size == len(rows):
            grid = np.full((ys.size, xs.size), np.nan)
            xi = np.searchsorted(xs, rows[cols[0]].round(9))
            yi = np.searchsorted(ys, rows[cols[1]].round(9))
            grid[yi, xi] = success
            return grid
    return success


def _grid_image(grid: np.ndarray, scale: int = 16) -> np.ndarray:
    g = np.atleast_2d(grid)
    rgb = np.zeros((*g.shape, 3), dtype=np.uint8)
    rgb[g >= 0.5] = (40, 170, 70)
    rgb[g < 0.5] = (200, 50, 50)
    return np.kron(rgb, np.ones((scale, scale, 1), dtype=np.uint8))


def _last_inferred(taskid: list[dict[str, Any]], after: str, task: str, default: int) -> int:
    """The id the protocol used for ``task`` in the last row (inferred, or its fallback)."""
    for r in taskid:
        if r["after_task"] == after and r["eval_task"] == task and r["inferred_id"] >= 0:
            return int(r["inferred_id"])
    return default


def write_recording(run: Any, method: Any, results: Any, path: Path) -> Path:
    """Write ``recording.rrd`` for a finished run.

    Rerun encodes the recording into memory and clbench's atomic writer puts the bytes on disk:
    rerun's own file writer, which on a full disk can die (a traceback), rename a truncated
    file into place or block a flush for good, never touches the file system.  Any failure to
    write is a ``ClbenchError`` and leaves no ``recording.rrd`` and no temporary file.
    """
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream("clbench", recording_id=f"{run.path.parent.name}-{run.path.name}", send_properties=False)
    stream = rec.binary_stream()
    data = b""
    try:
        _log_run(rec, run, method, results)
        data = _encoded(stream, path)
    finally:
        if not data:
            _discard(stream)
        rec.disconnect()
    try:
        atomic_write_bytes(path, data)
    except OSError as exc:
        raise ClbenchError(f"cannot write the recording {path}: {exc.strerror or exc} "
                           "(free some space and run again with --resume, or pass --no-record)") from None
    return path


def _encoded(stream: Any, path: Path) -> bytes:
    """The whole recording as .rrd bytes, waiting at most ``ENCODE_TIMEOUT`` seconds for rerun."""
    try:
        data = stream.read(flush=True, flush_timeout_sec=ENCODE_TIMEOUT)
    except Exception as exc:  # rerun raises plain exceptions from its native side, a timeout among them
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ClbenchError(f"rerun could not finish encoding the recording {path} (waited at most {ENCODE_TIMEOUT:g} s: "
                           f"{reason}); run again with --resume, or pass --no-record") from None
    if not data:
        raise ClbenchError(f"rerun encoded an empty recording for {path}; run again with --resume, or pass --no-record")
    return bytes(data)


def _discard(stream: Any) -> None:
    """Take what rerun encoded of an abandoned recording: a stream dropped unread makes rerun
    print a warning of its own beside clbench's one-line error."""
    try:
        stream.read(flush=True, flush_timeout_sec=1.0)
    except Exception:  # nothing more to do for a recording that is given up
        pass


def _log_run(rec: Any, run: Any, method: Any, results: Any) -> None:
    """Log the run's curves, evaluations, method extras and final-policy rollouts to ``rec``."""
    import rerun as rr

    from clbench.evaluation import rollout

    names = run.task_names

    for c in results.curves:
        rec.set_time("epoch", sequence=int(c["step"]))
        rec.log(f"train/{c['task']}/{c['name']}", rr.Scalars(float(c["value"])))

    rec.reset_time()
    R = np.asarray(results.rows, float)
    grid = pd.DataFrame(results.grid)
    for i, row in enumerate(R):
        after = "init" if i == 0 else names[i - 1]
        rec.set_time("after_task", sequence=i)
        filled = np.full_like(R, np.nan)
        filled[: i + 1] = R[: i + 1]
        rec.log("eval/R", rr.Tensor(filled, dim_names=("after", "task")))
        for j, task in enumerate(names):
            rec.log(f"eval/success/{task}", rr.Scalars(float(row[j])))
            rows = grid[(grid["after_task"] == after) & (grid["eval_task"] == task)]
            g = _grid_tensor(rows)
            dims = ("y", "x") if g.ndim == 2 else ("point",)
            rec.log(f"eval/grid/{task}/tensor", rr.Tensor(g, dim_names=dims))
            rec.log(f"eval/grid/{task}/image", rr.Image(_grid_image(g)))

    counted = [r for r in results.taskid if r["counted"]]
    if counted and any(r["inferred_id"] >= 0 for r in counted):
        from clbench.metrics import confusion_matrix

        C = confusion_matrix([r["true_id"] for r in counted], [r["inferred_id"] for r in counted], len(names))
        rec.log("eval/taskid_confusion", rr.Tensor(C, dim_names=("true", "inferred")), static=True)

    rec.reset_time()
    for entity, value in method.recording_extras():
        rec.log(entity, rr.Tensor(np.asarray(value, float)), static=True)

    for j, task in enumerate(run.tasks):
        if not task.geom_recording:
            continue
        conditions = task.test_conditions()[:ROLLOUT_POINTS]
        loggers: list[_GeomLogger] = []

        def on_step(sim: Any, t: int, _task: str = task.name, loggers: list[_GeomLogger] = loggers) -> None:
            if not loggers:
                loggers.extend(_GeomLogger(rec, f"rollouts/{_task}/point{k}", m) for k, m in enumerate(sim.models))
                for lg, d in zip(loggers, sim.datas):
                    lg.log(d, static_world=True)
            rec.set_time("sim_step", sequence=t)
            for lg, d in zip(loggers, sim.datas):
                lg.log(d, static_world=False)

        task_id = j if run.request.task_aware else _last_inferred(results.taskid, names[-1], task.name, len(names) - 1)
        rollout(method, task, task_id, conditions, run.spec.state_dim, on_step=on_step)
        for lg in loggers:
            if lg.paths:
                paths = np.stack(lg.paths, axis=1)  # (sites, T+1, 3)
                rec.log(f"{lg.base}/site_paths", rr.LineStrips3D(list(paths)), static=True)
