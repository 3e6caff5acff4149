"""The `inhand` command: the one place that sees every package (subcommands import lazily).

inhand sim-demo [--out DIR] [--params FILE]   grasp, descend, hold 0.5 N, scripted circle
inhand bench sim [--json]                     raw physics vs the full step with touch
inhand bench env [--json] [--num-envs 1 12 64 256]   the TorchRL environment vs raw physics
inhand strokes [--out PNG] [NAME ...]         plot target strokes (shapes, digits, text:...)
inhand estimate [--json OUT] [--plot PNG]     the tactile estimator against ground truth
inhand bench estimator [--json]               estimator latency vs scipy, FK time, env share
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from writing_rl.errors import InhandError


def _sim_demo(args: argparse.Namespace) -> int:
    from writing_rl.demo import DemoConfig, run_demo, write_demo
    from writing_rl.params import load_params, save_params

    params = load_params(args.params)
    config = DemoConfig(circle_radius=args.circle_radius, circles=args.circles, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_params(params, out / "params.json")  # the resolved parameters, before any work
    summary = write_demo(run_demo(params, config, progress=not args.quiet), out)
    print(json.dumps(summary, indent=2))
    print(f"wrote {out / 'summary.json'} and {out / 'sim_demo.png'}", file=sys.stderr)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from writing_rl.params import load_params

    params = load_params(args.params)
    if args.target == "sim":
        from writing_rl.bench import bench_sim

        result = bench_sim(params, policy_steps=args.steps, repeats=args.repeats)
    elif args.target == "estimator":
        from writing_rl.bench import bench_estimator

        result = bench_estimator(params=params)
    elif args.target == "env":
        from writing_rl.bench import bench_env

        result = bench_env(
            params,
            num_envs=tuple(args.num_envs),
            env_steps=args.env_steps,
            repeats=args.repeats,
            pool_size=args.pool_size,
            progress=not args.json,
        )
    else:  # argparse restricts the choices
        raise AssertionError(args.target)
    if args.json:
        print(json.dumps(result))
    elif "results" in result:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value:.6g}" if isinstance(value, float) else f"{key:28s} {value}")
    return 0


def _strokes(args: argparse.Namespace) -> int:
    from writing_rl.strokes import make_stroke, plot_strokes

    names = args.names or None
    for name in names or []:
        make_stroke(name)  # unknown names fail before plotting
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_strokes(out, names)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _estimate(args: argparse.Namespace) -> int:
    from writing_rl.estimate_eval import SCENARIOS, evaluate, plot
    from writing_rl.params import load_params

    params = load_params(args.params)
    scenarios = tuple(args.scenarios or SCENARIOS)
    for name in scenarios:
        if name not in SCENARIOS:
            raise InhandError(f"unknown scenario {name!r}: expected one of {list(SCENARIOS)}")
    report, runs = evaluate(
        params, scenarios=scenarios, max_steps=args.steps, progress=not args.quiet
    )
    text = json.dumps(report, indent=2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text)
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot(runs, args.plot, scenario=scenarios[0])
    print(text)
    return 0


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="inhand", description="A three-finger hand that writes with a pen using touch alone."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("sim-demo", help="grasp, descend, hold 0.5 N, draw a scripted circle")
    demo.add_argument("--out", default="runs/sim-demo", help="output folder (default: %(default)s)")
    demo.add_argument("--params", default=None, help="JSON parameter file (default: built-in)")
    demo.add_argument(
        "--circle-radius", type=float, default=0.0015, help="m (default: %(default)s)"
    )
    demo.add_argument("--circles", type=int, default=2)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_sim_demo)

    bench = sub.add_parser("bench", help="benchmarks (print JSON with --json)")
    bench.add_argument("target", choices=["sim", "env", "estimator"])
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--params", default=None)
    bench.add_argument("--steps", type=int, default=200, help="policy steps per timed block")
    bench.add_argument("--repeats", type=int, default=7)
    bench.add_argument(
        "--num-envs", type=int, nargs="+", default=[1, 12, 64, 256], help="env: batch sizes"
    )
    bench.add_argument(
        "--env-steps", type=int, default=4096, help="env: environment steps per timed block"
    )
    bench.add_argument("--pool-size", type=int, default=32, help="env: grasped variants")
    bench.set_defaults(func=_bench)

    estimate = sub.add_parser("estimate", help="the tactile estimator against ground truth")
    estimate.add_argument("--json", default=None, help="write the report here")
    estimate.add_argument("--plot", default=None, help="a Fig. 6-style PNG")
    estimate.add_argument("--params", default=None)
    estimate.add_argument("--steps", type=int, default=200, help="policy steps per episode")
    estimate.add_argument(
        "--scenarios",
        nargs="+",
        default=None,
        help="nominal contact_loss spikes randomized (default: all)",
    )
    estimate.add_argument("--quiet", action="store_true", help="no progress bar")
    estimate.set_defaults(func=_estimate)

    strokes = sub.add_parser("strokes", help="plot target strokes to a PNG")
    strokes.add_argument(
        "names", nargs="*", help="shapes, digits 0-9 or text:<string> (default: shapes, digits)"
    )
    strokes.add_argument("--out", default="docs/strokes.png", help="(default: %(default)s)")
    strokes.set_defaults(func=_strokes)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        return args.func(args)
    except InhandError as e:
        print(f"inhand: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
