"""Benchmark: retiming a plan of 6 strokes, batched vs one stroke at a time, and against TOPP-RA.

The plan: 6 smooth joint-space strokes (a minimum-jerk reach plus a side bump, 0.4-1.2 rad
long) from near the reset posture, first timed the raw planner's way
(`datafarm.planning.timing.time_scale`: limit-saturating uniform step dilated by TiPToP's 0.2,
sampled at 0.01 s). Their control-rate samples are the retimer's paths, their raw timing gives
c_traj before retiming.

1. Seconds per segment of `retime` on all 6 strokes at once (B = 6 x 16 candidates) against
   the same run's baseline of retiming the strokes one at a time (B = 16 per call). Same
   settings in both (the paper's: 500 iterations; --quick: 10). Also the batched wall time per
   iteration (selection included, amortised) and the seconds per segment it implies at 500
   iterations (an estimate, labelled so, for --quick runs), and the CPU seconds of each run
   (all threads). The float32 encoder's results depend slightly on the batch size, so batched
   and one-at-a-time durations can differ by a control step or so; the tests check equality
   in float64.
2. The same batched run without the limit penalty (`RetimeConfig.lambda_limit = 0`, the
   paper's objective alone): rejected candidates, fallback strokes, boundary speeds and c_traj
   against the penalised run's, and the penalty's time cost as a ratio.
3. The compute floor of the paper's settings: one c_traj forward + backward (the encoder
   alone: no time scaling, no limit penalty, no Adam) on a batch of 16 candidates per stroke,
   each as long as that stroke's retimed result, times 500 iterations, per segment. A
   retimer that runs the paper's 16 candidates for 500 iterations through this encoder spends
   about this long in the encoder alone on the machine at hand (an estimate: the candidates'
   durations spread around the result's); its ratio to the 0.5 s target says how far the
   target is from what the hardware allows.
4. TOPP-RA (`toppra`, time-optimal under the same velocity and acceleration limits, at rest at
   both ends) on the same paths: its duration over ours, both results' c_traj at 15 Hz, their
   peak limit ratios at the control timestep, and its compute time per segment against ours.
5. The successive-halving schedule (`RetimeConfig(schedule="halving")`, `HALVING`: all 16
   candidates for 300 iterations, the best 4 per stroke for up to 200 more, stopping once all
   have plateaued) against the paper's: time ratio, c_traj of the selected candidates (mean
   and max ratio per stroke), boundary speeds and limit ratios.

The cost: ``--model PATH`` loads a `ReferenceModel` bundle; without it a tiny model is trained
here (the paper's encoder architecture, 20 training steps on 40 synthetic teleoperation
episodes), so c_traj figures are only indicative. Torch uses ``--threads`` intra-op threads
(default 2: the target is stated for 2 cores). On a machine shared with other jobs, OpenMP
threads that wait for a busy core make multi-threaded wall times swing by several times:
compare within one run, and prefer --threads 1 there.

    .venv/bin/python bench/bench_retime.py [--quick] [--model PATH] [--threads N]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from datafarm.align.retime import (
    CostModel,
    RetimeConfig,
    RetimedStroke,
    arc_length_path,
    c_traj_of_frames,
    frame_counts,
    frame_times,
    retime,
)
from datafarm.planning.timing import time_scale
from datafarm.reference.latent import LatentConfig, fit_trajectory_cost
from datafarm.reference.synthetic import synthesize
from datafarm.reference.train_encoder import EncoderTrainConfig, train_encoder
from datafarm.robot import HOME, LIMITS

FS = 15.0
N_STROKES = 6
THREADS = 2


def tiny_cost() -> CostModel:
    """The paper's encoder trained for 20 steps on 40 synthetic episodes, with its latent Gaussian."""
    episodes = [ep.joint_position for ep in synthesize(40, seed=0)]
    cfg = EncoderTrainConfig(
        epochs=2, steps_per_epoch=10, batch_size=24, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=2,
        max_window=96, seed=1,
    )  # fmt: skip
    result = train_encoder(episodes, cfg, held_out_fraction=0.25, progress=False)
    cost, _ = fit_trajectory_cost(result, episodes, LatentConfig(segments_per_episode=4))
    return cost


def plan_strokes(seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """6 strokes with the raw planner timing: (paths as 0.01 s samples (n_i, 7), their times (n_i,))."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, 40)[:, None]
    paths, times = [], []
    for _ in range(N_STROKES):
        reach = rng.normal(size=7)
        reach *= rng.uniform(0.4, 1.2) / np.linalg.norm(reach)
        q = HOME + rng.normal(0.0, 0.1, 7) + reach * (10 * u**3 - 15 * u**4 + 6 * u**5)
        q = q + 0.15 * rng.normal(size=7) * np.sin(np.pi * u)
        timed = time_scale(q, profile="min_jerk")
        paths.append(np.array(timed.q))
        times.append(np.array(timed.t))
    return paths, times


def timed_retime(
    strokes: list[np.ndarray], model: CostModel, cfg: RetimeConfig, times: list[np.ndarray], batched: bool
) -> tuple[list[RetimedStroke], float, float]:
    """Retimed strokes, wall and CPU seconds (all threads): all strokes in one call, or one per stroke."""
    w0, c0 = time.perf_counter(), time.process_time()
    if batched:
        out = retime(strokes, model, cfg, times=times)
    else:
        out = [retime([s], model, cfg, times=[t])[0] for s, t in zip(strokes, times, strict=True)]
    return out, time.perf_counter() - w0, time.process_time() - c0


def toppra_stroke(path_q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """TOPP-RA on the arc-length polyline's waypoints (spline through them) -> (t (T,), q (T, 7)) at dt."""
    import toppra as ta  # optional: the benchmark's baseline only

    path = arc_length_path([path_q])
    n = int(path.n[0])
    s, q = path.s[0, :n].numpy(), path.q[0, :n].numpy()
    spline = ta.SplineInterpolator(s, q)
    constraints = [
        ta.constraint.JointVelocityConstraint(LIMITS.v_max),
        ta.constraint.JointAccelerationConstraint(LIMITS.a_max),
    ]
    instance = ta.algorithm.TOPPRA(constraints, spline, parametrizer="ParametrizeConstAccel")
    traj = instance.compute_trajectory(0.0, 0.0)
    t = np.arange(int(np.floor(traj.duration / dt)) + 1) * dt
    t = np.append(t, traj.duration) if traj.duration - t[-1] > 1e-9 else t
    return t, np.asarray(traj(t))


def limit_ratio(t: np.ndarray, q: np.ndarray) -> float:
    """max(|v| / v_max, |a| / a_max) by finite differences on samples (t (T,), q (T, 7))."""
    dt = np.diff(t)[:, None]
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / (0.5 * (dt[1:] + dt[:-1]))
    return float(max((np.abs(v) / LIMITS.v_max).max(), (np.abs(a) / LIMITS.a_max).max()))


@torch.no_grad()
def c_traj_of(model: CostModel, t: np.ndarray, q: np.ndarray) -> float:
    return float(model.c_traj(torch.tensor(q)[None], torch.tensor(t)[None])[0])


def compare_toppra(
    model: CostModel, paths: list[np.ndarray], ours: list[RetimedStroke], dt: float
) -> dict[str, float]:
    """TOPP-RA vs ours on the same paths and limits: duration ratio, c_traj at 15 Hz (the same
    c_traj call for both), limit ratios, TOPP-RA's compute seconds per segment."""
    dur, c_top, c_ours, lim, seconds = [], [], [], [], []
    for p, o in zip(paths, ours, strict=True):
        t0 = time.perf_counter()
        t, q = toppra_stroke(p, dt)
        seconds.append(time.perf_counter() - t0)
        dur.append(t[-1] / o.duration)
        c_top.append(c_traj_of(model, t, q))
        c_ours.append(c_traj_of(model, o.t, o.q))
        lim.append(limit_ratio(t, q))
    return {
        "toppra_over_ours_duration_median": float(np.median(dur)),
        "c_traj_toppra_median": float(np.median(c_top)),
        "c_traj_ours_median": float(np.median(c_ours)),
        "toppra_peak_limit_ratio_max": float(np.max(lim)),
        "toppra_s_per_segment": float(np.mean(seconds)),
    }


def encoder_floor(model: CostModel, out: list[RetimedStroke], cfg: RetimeConfig, reps: int = 5) -> float:
    """Seconds of one c_traj forward + backward on n_candidates rows per stroke, each row as long
    as its stroke's retimed duration (the batch an Adam iteration scores), median of `reps`."""
    tau = torch.tensor([o.duration for o in out], dtype=torch.float64).repeat_interleave(cfg.n_candidates)
    t = frame_times(tau, cfg.fs)  # (B, N)
    n = frame_counts(tau, cfg.fs)  # (B,)
    width = t.shape[1]
    rows = []
    for o in out:  # each stroke's own 15 Hz frames, padded with its last one
        q15 = torch.tensor(o.q15)
        rows.append(torch.cat([q15, q15[-1:].expand(max(width - len(q15), 0), -1)])[:width])
    q0 = torch.stack(rows).repeat_interleave(cfg.n_candidates, dim=0)  # (B, N, 7)
    seconds = []
    for _ in range(reps + 1):  # the first call prepares the shapes' kernels: not counted
        q = q0.clone().requires_grad_(True)
        w0 = time.perf_counter()
        c_traj_of_frames(model, q, t, n).sum().backward()
        seconds.append(time.perf_counter() - w0)
    return float(np.median(seconds[1:]))


def summary(out: list[RetimedStroke]) -> dict[str, float]:
    rec = [o.record for o in out]
    speeds = [v for r in rec for v in (r.v_start, r.v_end)]
    return {
        "c_traj_raw_median": float(np.median([r.c_traj_before for r in rec])),
        "c_traj_retimed_median": float(np.median([r.c_traj_after for r in rec])),
        "boundary_speed_median": float(np.median(speeds)),
        "duration_retimed_median_s": float(np.median([r.tau for r in rec])),
        "rejected_candidates_share": float(np.mean([r.n_rejected / r.n_candidates for r in rec])),
        "fallback_strokes": float(sum(r.fallback for r in rec)),
        "retimed_peak_limit_ratio_max": float(max(max(r.v_ratio, r.a_ratio) for r in rec)),
    }


# The schedule measured against the paper's (section 5 of the docstring).
HALVING = RetimeConfig(schedule="halving", stage_iterations=(300, 200), stage_keep=(16, 4))


def run(quick: bool = False, model_path: str | None = None, threads: int = THREADS) -> dict[str, Any]:
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if model_path:
            from datafarm.reference.bundle import ReferenceModel

            model: CostModel = ReferenceModel.load(model_path)
        else:
            model = tiny_cost()
        cfg = RetimeConfig(iterations=10 if quick else 500)
        paths, times = plan_strokes()
        single, t_single, cpu_single = timed_retime(paths, model, cfg, times, batched=False)
        batched, t_batched, cpu_batched = timed_retime(paths, model, cfg, times, batched=True)
        # Per Adam iteration: the batched run minus the same run with 0 iterations (its fixed costs).
        _, t_fixed, _ = timed_retime(paths, model, replace(cfg, iterations=0), times, batched=True)
        per_iter = max(t_batched - t_fixed, 0.0) / cfg.iterations
        figures: dict[str, Any] = {
            "threads": float(threads),
            "iterations": float(cfg.iterations),
            "s_per_segment_batched": t_batched / N_STROKES,
            "s_per_segment_one_at_a_time": t_single / N_STROKES,
            "one_at_a_time_over_batched": t_single / t_batched,
            "cpu_s_per_segment_batched": cpu_batched / N_STROKES,
            "cpu_s_per_segment_one_at_a_time": cpu_single / N_STROKES,
            "ms_per_iteration_batched": 1e3 * per_iter,
            "s_fixed_per_plan_batched": t_fixed,
            "s_per_segment_batched_at_500_iterations_est": (t_fixed + per_iter * 500) / N_STROKES,
            "batched_vs_single_tau_max_rel_diff": float(
                max(abs(a.duration - b.duration) / b.duration for a, b in zip(single, batched, strict=True))
            ),
            **summary(batched),
        }
        # The limit penalty (not the paper's) against the paper's objective alone, same run.
        plain_cfg = replace(cfg, lambda_limit=0.0)
        unpenalised, t_plain, _ = timed_retime(paths, model, plain_cfg, times, batched=True)
        plain = summary(unpenalised)
        for key in ("rejected_candidates_share", "fallback_strokes", "boundary_speed_median"):
            figures[f"without_limit_penalty_{key}"] = plain[key]
        figures["without_limit_penalty_c_traj_retimed_median"] = plain["c_traj_retimed_median"]
        figures["with_over_without_limit_penalty_time"] = t_batched / t_plain
        floor = encoder_floor(model, batched, cfg) * 500 / N_STROKES
        figures["encoder_floor_s_per_segment_at_500_iterations"] = floor
        figures["target_0p5_s_over_encoder_floor"] = 0.5 / floor
        # The successive-halving schedule with early stopping against the paper's, same run
        # (its stages scaled down with --quick).
        stages = (3, 3, 4) if quick else HALVING.stage_iterations
        halving_cfg = replace(cfg, schedule="halving", stage_iterations=stages)
        halved, t_halved, _ = timed_retime(paths, model, halving_cfg, times, batched=True)
        figures["halving_s_per_segment"] = t_halved / N_STROKES
        figures["paper_over_halving_time"] = t_batched / t_halved
        ratios = [h.record.c_traj_after / b.record.c_traj_after for h, b in zip(halved, batched, strict=True)]
        figures["halving_over_paper_c_traj_mean"] = float(np.mean(ratios))
        figures["halving_over_paper_c_traj_max"] = float(np.max(ratios))
        halved_summary = summary(halved)
        for key in ("boundary_speed_median", "retimed_peak_limit_ratio_max", "fallback_strokes"):
            figures[f"halving_{key}"] = halved_summary[key]
        figures.update(compare_toppra(model, paths, batched, cfg.control_dt))
        figures["ours_over_toppra_compute_time"] = (
            figures["s_per_segment_batched"] / figures["toppra_s_per_segment"]
        )
    finally:
        torch.set_num_threads(previous)
    for name, value in figures.items():
        print(f"{name:>44}: {value:,.4f}")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 Adam iterations instead of the paper's 500")
    parser.add_argument(
        "--model", default=None, help="a ReferenceModel bundle folder (default: a tiny model)"
    )
    parser.add_argument("--threads", type=int, default=THREADS, help="torch intra-op threads")
    args = parser.parse_args()
    run(quick=args.quick, model_path=args.model, threads=args.threads)
