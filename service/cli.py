"""The ``pi-observer`` command line: one entry point, a subcommand per job."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .cli_args import OneLineParser, float_list, int_in, nonnegative_float, positive_float, usage_error  # noqa: F401 (re-exported)


def _add_reproduce(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="rerun the paper's F-16 or quadcopter study with the literal observer",
        description=(
            "Run one of the paper's simulation studies (Sec. IV) with the observer exactly as "
            "written, (14)-(20), and the printed parameters. Writes outputs.png, weights.png, "
            "states.png, output_errors.png and metrics.json into --out, and prints the key "
            "metrics. Parameters the paper does not state are flags."
        ),
    )
    p.add_argument("study", choices=["f16", "quadcopter"], help="which study of the paper")
    p.add_argument("--out", type=Path, required=True, help="directory for the figures and metrics.json")
    p.add_argument("--noise", type=nonnegative_float, default=0.02,
                   help="std of the Gaussian noise on each measured output (default: 0.02)")
    p.add_argument("--duration", type=positive_float, default=20.0, help="simulated seconds (default: 20)")
    p.add_argument("--step", type=positive_float, default=1e-4,
                   help="sample interval = observer step in seconds (default: 1e-4)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default: 0)")
    p.add_argument("--gains", type=float_list, default=(),
                   help="the unknown stabilising feedback: F-16 'L1,L2,L3' (default 0,0,0: F is "
                        "already Hurwitz); quadcopter 'kp,kd' of a per-axis PD (default 1,1.8)")
    p.add_argument("--initial-term", choices=["paper", "none"], default="paper",
                   help="F-16: keep the decaying e^{Kt} z0 of (11) with the printed P and D "
                        "('paper', default) or drop it as (15) does ('none')")
    p.add_argument("--drive", choices=["model", "measurement"], default="model",
                   help="filters driven by the model output w (the paper, default) or by y (series-parallel)")
    p.set_defaults(func=_cmd_reproduce)


def _cmd_reproduce(args) -> int:
    from pi_common.extras import MissingExtraError

    try:
        from .studies.figures import write_study
    except MissingExtraError as exc:
        return usage_error("pi-observer reproduce", exc)
    from .studies.paper_studies import StudySettings, run_f16, run_quadcopter

    settings = StudySettings(noise_sigma=args.noise, duration_s=args.duration, step_s=args.step,
                             seed=args.seed, gains=args.gains, initial_term=args.initial_term,
                             drive=args.drive)
    from .preflight import PreflightError, check_output_file

    try:  # the figures' folder is checked before the study runs
        check_output_file(Path(args.out) / "metrics.json", "--out")
    except PreflightError as exc:
        return usage_error("pi-observer reproduce", exc)
    t0 = time.perf_counter()
    try:
        res = run_f16(settings) if args.study == "f16" else run_quadcopter(settings)
    except ValueError as exc:
        return usage_error("pi-observer reproduce", exc)
    try:
        paths = write_study(res, args.out)
    except OSError as exc:
        print(f"pi-observer reproduce: error: --out {args.out}: cannot write ({exc.strerror or exc})", file=sys.stderr)
        return 1
    m = res.metrics
    print(f"study {m['study']}: {m['weights']} weights, {args.duration:g} s at step {args.step:g} s, "
          f"noise {args.noise:g}, ran in {time.perf_counter() - t0:.1f} s")
    print(f"{'state':>6} {'RMSE (last half)':>17} {'truth RMS':>10}")
    for name, v in m["rmse_last_half"].items():
        print(f"{name:>6} {v:17.4g} {m['truth_rms_last_half'][name]:10.4g}")
    print(f"output error |y - w|: final {m['output_error_norm_final']:.4g}, mean over last 1 s "
          f"{m['output_error_norm_mean_last_1s']:.4g} (noise alone: {m['measurement_noise_norm_expected']:.4g})")
    print(f"||W_hat||: final {m['weight_norm_final']:.4g}; ||Q_hat - Q||: {m['Q_error_initial']:.5g} -> "
          f"{m['Q_error_final']:.5g} (||Q|| = {m['true_Q_norm']:.5g})")
    print(f"unmeasured rows of Q_hat moved by at most {m['unmeasured_rows_max_change']:.3g}")
    ts = m["weights_settle_time_s"]
    print("weights settle: " + (f"yes, at {ts:.2f} s" if ts is not None else "no"))
    rounded = lambda row: [round(float(v), 4) for v in row]
    print(f"model state at the end: {rounded(res.z[-1])}; truth: {rounded(res.x[-1])}")
    for path in paths:
        print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree (kept in one place so --help stays complete)."""
    parser = OneLineParser(
        prog="pi-observer",
        description=(
            "Physics-informed state observer for PX4/MAVLink quadcopters: estimates velocities "
            "from position and attitude telemetry, live or from logs, and shows the estimates and "
            "the observer's weights in Rerun."
        ),
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_reproduce(sub)
    from .replay.cli import add_replay_command
    from .run_cli import add_run_command

    add_run_command(sub)  # run (issue 5)
    add_replay_command(sub)  # replay (issue 6)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point."""
    from .runtime import ensure_numba_cache, seed_numba_cache

    ensure_numba_cache()  # before numba is imported: a sandboxed service has no writable __pycache__ or home
    seed_numba_cache()  # and before any kernel is loaded: the ones the wheel shipped, where numba will look
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
