"""Is the door task solvable?  The generic iLQR teacher at the 4 training conditions.

    python studies/door_ilqr_check.py [--conditions 0,1,2,3] [--rollouts 10]
                                         [--noise 0.1,0.2] [--validation] [--seed 0]

Per condition it runs ``clbench.control.teacher.solve_condition`` (the door's staged solve and
initial guesses, see ``clbench.tasks.door``), replays the noise-free closed loop through
``task.batch`` (nominal success, score = least-open angle of the last 10 steps, most open
angle), then ``--rollouts`` noisy closed-loop rollouts per noise level with the teacher's
noise (smoothed, scaled by ``task.teacher_noise_scale``) and feedback gains (from
``task.teacher_gain_model``).  Seeds follow ``teacher.generate``'s scheme, so the numbers are
those a teacher dataset of this seed would report for the first noise level.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clbench.tasks.door import DoorTask  # noqa: E402

try:
    from clbench.control import teacher
    from clbench.control.ilqr import smooth_noise
except ModuleNotFoundError as exc:  # pragma: no cover - the control package is part of clbench
    raise SystemExit(f"clbench.control is needed: {exc}") from exc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="0,1,2,3", help="indices into the condition list")
    ap.add_argument("--rollouts", type=int, default=10)
    ap.add_argument("--noise", default="0.1", help="comma list of teacher noise_std levels")
    ap.add_argument("--validation", action="store_true", help="validation conditions instead")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    task = DoorTask()
    levels = [float(v) for v in args.noise.split(",")]
    cfg = teacher.TeacherConfig(trajectories_per_condition=args.rollouts, noise_std=levels[0])
    conds = task.validation_conditions() if args.validation else task.train_conditions()
    streams = np.random.SeedSequence(args.seed).spawn(len(conds))
    noisy_head = "  ".join(f"noisy@{lv:g}" for lv in levels)
    print(f"door iLQR check ({'validation' if args.validation else 'training'} conditions, seed {args.seed})")
    print(f"condition       nominal  score   max_open  {noisy_head}  iters  solve_s  total_s")
    total_ok = 0
    for i in [int(s) for s in args.conditions.split(",")]:
        cond = conds[i]
        t0 = time.perf_counter()
        guess_ss, noise_ss = streams[i].spawn(2)
        solved = teacher.solve_condition(task, cond, cfg, np.random.default_rng(guess_ss))
        res, K, rec = solved["result"], solved["K"], solved["record"]
        nu = res.controls.shape[1]
        zero = np.zeros((1, task.horizon, nu))
        _, _, nom, _ = teacher.closed_loop(task, cond, res.states, res.controls, K, zero)
        ok = bool(nom.success[0])
        total_ok += ok
        rng = np.random.default_rng(noise_ss)
        scale = teacher.noise_scale(task, cond, task.model_for(cond))
        wins = []
        for lv in levels:
            eps = smooth_noise(rng, (args.rollouts, task.horizon, nu), cfg.noise_smoothing)
            _, _, out, _ = teacher.closed_loop(task, cond, res.states, res.controls, K, lv * scale * eps)
            wins.append(f"{int(out.success.sum()):>{len(f'noisy@{lv:g}') - 3}d}/{args.rollouts:<2d}")
        p = cond.params
        print(
            f"({p['x']:.3f},{p['y']:.3f})  {str(ok):7s}  {nom.score[0]:+.3f}  "
            f"{nom.extras['max_open'][0]:+.3f}    {'  '.join(wins)}  {rec['iterations']:5d}  "
            f"{rec['ilqr_time_s']:7.1f}  {time.perf_counter() - t0:7.1f}",
            flush=True,
        )
    print(f"nominal success {total_ok}/{len(args.conditions.split(','))}")


if __name__ == "__main__":
    main()
