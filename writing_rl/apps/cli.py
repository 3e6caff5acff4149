"""The `inhand` command: the one place that sees every package (subcommands import lazily).

inhand sim-demo [--out DIR] [--params FILE]   grasp, descend, hold 0.5 N, scripted circle
inhand grasp-probe [--amplitude MM] [--params FILE]   how far the tip follows the fingers
inhand bench sim [--json]                     raw physics vs the full step with touch
inhand bench env [--json] [--num-envs 1 12 64 256]   the TorchRL environment vs raw physics
inhand strokes [--out PNG] [NAME ...]         plot target strokes (shapes, digits, text:...)
inhand estimate [--json OUT] [--plot PNG]     the tactile estimator against ground truth
inhand train [--run DIR] [--preset P] [--<setting> V ...] | --resume DIR   PPO (TorchRL)
inhand evaluate [CKPT] [--json OUT]           a policy on Table I's shapes, digits and text
inhand write TEXT [--checkpoint CKPT] --out PNG   the hand writes TEXT in simulation
inhand tools [CKPT] [--json OUT]              the policy zero-shot on other pens (a sweep)
inhand ablation [--train] [--json OUT]        Raw SP, Compliant SP and full (Fig. 8)
inhand bench estimator [--json]               estimator latency vs scipy, FK time, env share
inhand bench train [--json]                   PPO frames/s end to end vs collection only
inhand bench train --collectors 1 2 [--ray local --workers 1 2] [--json]
                                              the same in worker processes / on Ray workers
inhand record-sim joint|tactile --out FILE    a recording from the simulator (known answers)
inhand calibrate tactile|joints REC... --out FILE   fit the taxel curve (LM) / gains (CMA-ES)
inhand bench calibrate [--json]               fit wall times, CMA-ES sim speed vs raw
inhand bench gap-cost [--durations S ...] [--repeats N]
                                              the taxel gap workflow's time against frames
inhand gap REC... --out DIR                   name the effect the simulator is missing
inhand export [CKPT] --out DIR                the policy as ONNX + TorchScript + manifest
inhand replay EXPORT_DIR --stroke NAME        the controller step driving the simulated hand
inhand bench controller [--json]              per-step latency of each backend
inhand gap-benchmark [--seeds N] [--first-seed S] [--json]  the gap workflow's test protocol
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from writing_rl.errors import InhandError, ParameterError


def _at_least(option: str, value, least: float) -> None:
    """Refuse a numeric option below `least` (or not finite) before any work, in one line."""
    values = value if isinstance(value, list | tuple) else [value]
    for v in values:
        if v is None:
            continue
        if not (v == v and abs(v) != float("inf")) or v < least:  # NaN, inf, too small
            raise InhandError(f"{option} {v!r}: expected a finite number >= {least}")


def _json(obj, indent: int | None = None) -> str:
    """Standard JSON for what a command prints: a number that is not finite (a glyph not
    written, an empty bin) is null, never NaN, so any JSON reader can take the output."""
    from writing_rl.json_text import dumps

    return dumps(obj, indent=indent)


def _sim_demo(args: argparse.Namespace) -> int:
    from writing_rl.apps.demo import DemoConfig, run_demo, write_demo
    from writing_rl.sim.params import load_params, save_params

    _at_least("--seed", args.seed, 0)
    params = load_params(args.params)
    config = DemoConfig(circle_radius=args.circle_radius, circles=args.circles, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_params(params, out / "params.json")  # the resolved parameters, before any work
    summary = write_demo(run_demo(params, config, progress=not args.quiet), out)
    print(_json(summary, indent=2))
    print(f"wrote {out / 'summary.json'} and {out / 'sim_demo.png'}", file=sys.stderr)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from writing_rl.sim.params import load_params

    for option in ("steps", "repeats", "num_envs", "env_steps", "pool_size"):
        _at_least("--" + option.replace("_", "-"), getattr(args, option), 1)
    params = load_params(args.params)
    if args.target == "sim":
        from writing_rl.apps.bench import bench_sim

        result = bench_sim(
            params, policy_steps=args.steps, repeats=7 if args.repeats is None else args.repeats
        )
    elif args.target == "controller":
        from writing_rl.apps.bench import bench_controller

        result = bench_controller(params)
    elif args.target == "legibility":
        from writing_rl.apps.bench_legibility import bench_legibility

        result = bench_legibility()
    elif args.target == "calibrate":
        from calibration.commands import bench_calibrate

        result = bench_calibrate(params)
    elif args.target == "gap-cost":
        from calibration.gap.cost import bench_gap_cost

        result = bench_gap_cost(
            params,
            durations_s=tuple(args.durations),
            repeats=1 if args.repeats is None else args.repeats,
        )
    elif args.target == "train" and args.workers and not args.ray:
        raise InhandError("--workers counts Ray workers: give --ray ADDRESS (or local) too")
    elif args.target == "train" and (args.collectors or args.ray):
        from writing_rl.apps.bench_collection import bench_collection

        for n in [*(args.collectors or []), *(args.workers or [])]:
            _at_least("--collectors / --workers", n, 1)
        _at_least("--batches", args.batches, 1)
        result = bench_collection(
            collectors=tuple(args.collectors or ()),
            ray=args.ray,
            workers=tuple(args.workers or (1, 2)),
            batches=args.batches,
            params=params,
        )
    elif args.target == "train":
        from writing_rl.apps.bench import bench_train

        result = bench_train(params=params)
    elif args.target == "estimator":
        from writing_rl.apps.bench import bench_estimator

        result = bench_estimator(params=params)
    elif args.target == "env":
        from writing_rl.apps.bench import bench_env

        result = bench_env(
            params,
            num_envs=tuple(args.num_envs),
            env_steps=args.env_steps,
            repeats=7 if args.repeats is None else args.repeats,
            pool_size=args.pool_size,
            progress=not args.json,
        )
    else:  # argparse restricts the choices
        raise AssertionError(args.target)
    if args.json:
        print(_json(result))
    elif "results" in result:
        print(_json(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value:.6g}" if isinstance(value, float) else f"{key:28s} {value}")
    return 0


def _strokes(args: argparse.Namespace) -> int:
    from writing_rl.task.strokes import make_stroke, plot_strokes

    names = args.names or None
    for name in names or []:
        make_stroke(name)  # unknown names fail before plotting
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_strokes(out, names)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _estimate(args: argparse.Namespace) -> int:
    from writing_rl.apps.estimate_eval import SCENARIOS, evaluate, plot
    from writing_rl.sim.params import load_params

    _at_least("--steps", args.steps, 1)
    params = load_params(args.params)
    scenarios = tuple(args.scenarios or SCENARIOS)
    for name in scenarios:
        if name not in SCENARIOS:
            raise InhandError(f"unknown scenario {name!r}: expected one of {list(SCENARIOS)}")
    report, runs = evaluate(
        params, scenarios=scenarios, max_steps=args.steps, progress=not args.quiet
    )
    # standard JSON: an empty bin's statistics (NaN) are written as null
    text = _json(report, indent=2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text)
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot(runs, args.plot, scenario=scenarios[0])
    print(text)
    return 0


def _train(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from writing_rl.learn.config import TrainConfig, make_config
    from writing_rl.learn.train import train_main
    from writing_rl.sim.params import load_params

    if args.resume:
        given = [
            f.name
            for f in fields(TrainConfig)
            if f.name not in ("preset", "total_frames")
            and getattr(args, f"set_{f.name}") is not None
        ]
        if args.preset is not None:
            given.append("--preset")
        if given or args.params or args.init_from:
            raise InhandError(
                f"--resume continues a run with its saved settings; only --total-frames may "
                f"change (to extend it), not "
                f"{', '.join(given) or ('--params' if args.params else '--init-from')}"
            )
        trainer = train_main(
            None,
            None,
            Path(args.resume),
            resume=True,
            progress=not args.quiet,
            total_frames=args.set_total_frames,
        )
    else:
        overrides = {}
        for f in fields(TrainConfig):
            if f.name == "preset":
                continue
            value = getattr(args, f"set_{f.name}")
            if value is not None:
                overrides[f.name] = tuple(value) if isinstance(value, list) else value
        preset = args.preset or "default"
        config = make_config(preset, **overrides)
        if config.ray:  # Ray installed and its head answering, before the run folder
            from writing_rl.learn.collection import check_ray

            check_ray(config.ray)
        run = Path(args.run) if args.run else Path("runs") / f"train-{preset}"
        trainer = train_main(
            config,
            load_params(args.params),
            run,
            progress=not args.quiet,
            init_from=Path(args.init_from) if args.init_from else None,
        )
    print(_json({"run": str(trainer.run_dir), "frames": trainer.frames,
                 "iterations": trainer.iteration}))  # fmt: skip
    return 0


def _boolean(text: str) -> bool:
    """A command-line boolean: true/false, yes/no, 1/0 (any case); anything else is refused."""
    v = text.strip().lower()
    if v in ("1", "true", "yes"):
        return True
    if v in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean: use true or false")


def evaluation_path(checkpoint: Path, json_arg: str | None) -> Path:
    """Where `inhand evaluate` writes its JSON (the .md and .png go beside it): `--json`, else
    beside a run's checkpoint; the shipped policy's committed evaluation is never rewritten."""
    from writing_rl.learn.evaluate import SHIPPED

    if json_arg:
        return Path(json_arg)
    if checkpoint.resolve() == SHIPPED.resolve():
        return Path("runs/evaluate-shipped/evaluate.json")
    return checkpoint.parent / "evaluate.json"


def _arm_follow(value: float | None) -> float:
    """`--arm-follow` (None: `writing_rl.learn.write.ARM_FOLLOW`), refused before any work
    unless a share in [0, 1] (`write.check_arm_follow`)."""
    from writing_rl.learn.write import ARM_FOLLOW, check_arm_follow

    try:
        return check_arm_follow(ARM_FOLLOW if value is None else value)
    except ParameterError:
        raise InhandError(f"--arm-follow {value!r}: expected a share from 0 to 1") from None


def _evaluate(args: argparse.Namespace) -> int:
    from writing_rl.learn.evaluate import SHIPPED, evaluate_checkpoint, write_report

    path = Path(args.checkpoint) if args.checkpoint else SHIPPED
    _at_least("--size", args.size, 0.1)  # mm
    _at_least("--episodes", args.episodes, 1)
    _at_least("--glyph-speed", args.glyph_speed, 0.1)  # mm/s (None: the policy's)
    report, runs = evaluate_checkpoint(
        path,
        text=args.text,
        progress=not args.quiet,
        size_mm=args.size,
        episodes=args.episodes,
        glyph_speed_mm_s=args.glyph_speed,
        arm_follow=_arm_follow(args.arm_follow),
    )
    out = evaluation_path(path, args.json)  # write_report makes its folder
    write_report(report, runs, out.with_suffix(""))
    print(_json(report["shapes"], indent=2))
    text_png = out.with_name(out.stem + "_text.png")
    print(
        f"wrote {out}, {out.with_suffix('.md')}, {out.with_suffix('.png')}, {text_png}",
        file=sys.stderr,
    )
    return 0


def _tools(args: argparse.Namespace) -> int:
    from writing_rl.learn.evaluate import SHIPPED
    from writing_rl.learn.tool_sweep import STEPS, sweep, write_sweep

    path = Path(args.checkpoint) if args.checkpoint else SHIPPED
    _at_least("--episodes", args.episodes, 1)
    steps = STEPS if args.steps is None else tuple(args.steps)
    report = sweep(
        path,
        episodes=args.episodes,
        properties=tuple(args.properties),
        steps=steps,
        combinations=None if args.combinations else {},
        progress=not args.quiet,
    )
    written = write_sweep(report, args.json)
    print(_json(report["summary"], indent=2))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


def _ablation(args: argparse.Namespace) -> int:
    from writing_rl.learn.ablation import evaluate_all, train_all, train_commands, write_ablation
    from writing_rl.task.writing_task import as_stroke

    _at_least("--seeds", args.seeds, 0)
    _at_least("--frames", args.frames, 1)
    for name in args.strokes:
        as_stroke(name)  # an unknown stroke is refused before any work
    _at_least("--critic-warmup-frames", args.critic_warmup_frames, 0)
    init = Path(args.init_from) if args.init_from else None
    if init is not None and not init.exists():
        raise InhandError(f"--init-from {init}: no such checkpoint")
    warmup = args.critic_warmup_frames if init is not None else 0
    if args.commands:
        lines = train_commands(args.root, args.seeds, args.frames, args.strokes, init, warmup)
        print("\n".join(lines))
        return 0
    if args.train:
        train_all(
            args.root,
            args.seeds,
            args.frames,
            args.strokes,
            progress=not args.quiet,
            init_from=init,
            critic_warmup_frames=warmup,
        )
    report = evaluate_all(args.root, args.seeds, args.strokes, progress=not args.quiet)
    written = write_ablation(report, args.json)
    print(_json({"summary": report["summary"], "ordering": report["ordering"]}, indent=2))
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


def _write(args: argparse.Namespace) -> int:
    from writing_rl.learn.evaluate import SHIPPED, load_policy
    from writing_rl.learn.write import glyph_metrics, plot_text, text_layout, write_text

    _at_least("--size", args.size, 0.1)  # mm
    _at_least("--speed", args.speed, 0.1)  # mm/s (None: the policy's)
    _at_least("--line-mm", args.line_mm, 1.0)  # mm (None: the arm's reach)
    _at_least("--slide-limit-mm", args.slide_limit_mm, 0.1)  # mm
    _at_least("--seed", args.seed, 0)
    follow = _arm_follow(args.arm_follow)
    text_layout(args.text, args.size, args.line_mm)  # bad text or page: refused before loading
    actor, config, params = load_policy(Path(args.checkpoint) if args.checkpoint else SHIPPED)
    run = write_text(
        actor,
        params,
        config,
        args.text,
        args.size,
        progress=not args.quiet,
        speed_mm_s=args.speed,
        arm_follow=follow,
        line_mm=args.line_mm,
        slide_limit_mm=args.slide_limit_mm,
        seed=args.seed,
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_text(run, out)
    print(_json(glyph_metrics(run), indent=2))
    if run["dropped_at"] is not None:
        k = run["dropped_at"]
        cause = run["drop_cause"] or "unknown cause"
        if cause == "slid":
            cause = f"the grasp slid {run['slide_limit_mm']:g} mm on the pen: --slide-limit-mm"
        print(
            f"the hand dropped the pen ({cause}) in glyph {k} "
            f"({run['glyphs'][k].char!r}): nothing after it was written",
            file=sys.stderr,
        )
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _record_sim(args: argparse.Namespace) -> int:
    from calibration.commands import record
    from writing_rl.sim.params import load_params

    _at_least("--seed", args.seed, 0)
    _at_least("--sensor-seed", args.sensor_seed, 0)
    effects = {}
    for item in args.effect or []:
        name, _, value = item.partition("=")
        try:
            effects[name] = float(value)
        except ValueError:
            raise InhandError(f"--effect {item!r}: expected NAME=VALUE") from None
    path = record(
        args.kind,
        args.out,
        load_params(args.params),
        args.signal,
        args.seed,
        effects,
        args.ar1,
        pattern=args.pattern,
        sensor_seed=args.sensor_seed,
    )
    print(_json({"recording": path}))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from calibration.commands import calibrate_joints, calibrate_tactile
    from writing_rl.sim.params import load_params

    params = load_params(args.params)
    if args.kind == "tactile":
        result = calibrate_tactile(args.recordings, args.out, params)
    else:
        result = calibrate_joints(
            args.recordings,
            args.out,
            params,
            args.grouping,
            args.generations,
            args.plot,
            progress=not args.quiet,
            polish=args.polish,
            threads=args.threads,
            popsize=args.popsize,
        )
    print(_json(result))
    return 0


def _gap(args: argparse.Namespace) -> int:
    from calibration.gap import run_gap, write_report
    from calibration.recordings import RecordingError, TactilePress, load_recording
    from writing_rl.sim.params import load_params

    _at_least("--max-effects", args.max_effects, 0)
    _at_least("--gain-prior-sd", args.gain_prior_sd, 1e-9)
    params = load_params(args.params)
    recs = [load_recording(p) for p in args.recordings]
    fingers = {r.finger for r in recs if isinstance(r, TactilePress)}
    if len(fingers) > 1:
        raise RecordingError(
            f"tactile presses of several fingertips {sorted(fingers)}: one fingertip per call"
        )
    try:
        report = run_gap(
            recs,
            params,
            max_effects=args.max_effects,
            progress=not args.quiet,
            gain_prior_sd=args.gain_prior_sd,
        )
    except ValueError as e:
        raise InhandError(str(e)) from None
    write_report(report, args.out, params)
    report.pop("_traces", None)
    print(_json({k: report[k] for k in ("effects", "rejected", "gap", "unexplained")}))
    return 0


def _gap_benchmark(args: argparse.Namespace) -> int:
    from calibration.gap.benchmark import benchmark, goals, markdown, merge

    _at_least("--seeds", args.seeds, 1)
    _at_least("--first-seed", args.first_seed, 0)
    _at_least("--jobs", args.jobs, 1)
    try:
        if args.merge:
            runs = []
            for path in args.merge:
                try:
                    runs.append(json.loads(Path(path).read_text()))
                except (OSError, json.JSONDecodeError) as e:
                    raise InhandError(f"--merge {path}: not a gap-benchmark JSON ({e})") from None
            result = merge(runs)
        else:
            result = benchmark(
                args.seeds,
                args.scenarios,
                progress=not args.quiet,
                jobs=args.jobs,
                first_seed=args.first_seed,
                blind=not args.told,
            )
    except ValueError as e:
        raise InhandError(str(e)) from None
    result["goals"] = goals(result)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(result))
    print(_json(result) if args.json else _json(result, indent=2))
    return 0


def _export(args: argparse.Namespace) -> int:
    from writing_rl.deploy.export import export
    from writing_rl.learn.evaluate import SHIPPED

    manifest = export(Path(args.checkpoint) if args.checkpoint else SHIPPED, args.out)
    print(_json(manifest))
    return 0


def _average(args: argparse.Namespace) -> int:
    from writing_rl.learn.average import mixing_weights, save_average

    weights = mixing_weights(args.weights, len(args.checkpoints))  # refused before any loading
    out = save_average(args.checkpoints, args.out, history=args.history, weights=weights)
    averaged = [str(c) for c in args.checkpoints]
    print(_json({"policy": str(out), "averaged": averaged, "weights": weights}))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from writing_rl.deploy.controller import replay

    _at_least("--seed", args.seed, 0)
    print(_json(replay(args.export_dir, args.stroke, args.backend, args.seed), indent=2))
    return 0


def _add_train_options(parser: argparse.ArgumentParser) -> None:
    from dataclasses import MISSING, fields
    from typing import Literal, get_args, get_origin, get_type_hints

    from writing_rl.learn.config import TrainConfig

    hints = get_type_hints(TrainConfig)
    for f in fields(TrainConfig):
        if f.name == "preset":
            continue
        default = f.default if f.default is not MISSING else f.default_factory()
        flag = "--" + f.name.replace("_", "-")
        kind = type(default)
        if get_origin(hints[f.name]) is Literal:  # a choice: refused by argparse, before work
            parser.add_argument(
                flag,
                dest=f"set_{f.name}",
                choices=get_args(hints[f.name]),
                default=None,
                help=f"(default: {default})",
            )
            continue
        if kind is bool:
            parser.add_argument(
                flag,
                dest=f"set_{f.name}",
                type=_boolean,
                default=None,
                metavar="BOOL",
                help=f"(default: {default})",
            )
        elif kind is tuple:
            numbers = get_args(hints[f.name])[0] is float
            parser.add_argument(
                flag,
                dest=f"set_{f.name}",
                nargs="+",
                type=float if numbers else str,
                default=None,
                **(
                    {"metavar": _TRAIN_OPTION_METAVAR[f.name]}
                    if f.name in _TRAIN_OPTION_METAVAR
                    else {}
                ),
                help=_TRAIN_OPTION_HELP.get(f.name, "")
                + f"(default: {' '.join(f'{v:g}' if numbers else v for v in default) or 'none'})",
            )
        else:
            parser.add_argument(
                flag,
                dest=f"set_{f.name}",
                type=kind,
                default=None,
                help=_TRAIN_OPTION_HELP.get(f.name, "") + f"(default: {default!r})",
            )


_TRAIN_OPTION_HELP = {
    "collectors": "processes collecting on this machine, each with num_envs / N environments "
    "and --physics-threads threads (TorchRL's MultiSyncCollector) ",
    "ray": "collect on a Ray cluster at this address (HEAD:6379; 'local' starts one here) with "
    '--workers workers; needs pip install -e ".[distributed]" ',
    "workers": "Ray workers (with --ray) ",
    "speed": "m/s along the shapes (Table I's pace by default) ",
    "glyph_speed_mm_s": "mm/s along the digits and text, in training and in this policy's "
    "evaluation and writing; 0: --speed ",
    "chain_glyphs": "in training, the probability that a completed glyph is followed by another "
    "in the same grasp (the pen slid and tilted as it is), as inhand write writes a line ",
    "randomize_widths": "in training, replace (or add) rows of the randomization table: "
    "section.name=half-width entries, e.g. pen.pad_friction=0.4 (the table's 0.25); "
    "evaluation and inhand tools keep the table ",
}
"""Help for the training options whose name alone does not say enough."""

_TRAIN_OPTION_METAVAR = {"randomize_widths": "SECTION.NAME=W"}


def _parser_sim_demo(sub) -> None:
    """`inhand sim-demo`."""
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


def _grasp_probe(args: argparse.Namespace) -> int:
    from writing_rl.apps.grasp_probe import grasp_probe
    from writing_rl.sim.params import load_params

    _at_least("--amplitude", args.amplitude, 0.05)  # mm
    print(_json(grasp_probe(load_params(args.params), args.amplitude / 1000), indent=2))
    return 0


def _parser_grasp_probe(sub) -> None:
    """`inhand grasp-probe`."""
    probe = sub.add_parser(
        "grasp-probe", help="the tip's response to scripted finger moves, direction by direction"
    )
    probe.add_argument(
        "--amplitude", type=float, default=3.0, help="mm of pad motion (default: %(default)s)"
    )
    probe.add_argument("--params", default=None, help="JSON parameter file (default: built-in)")
    probe.set_defaults(func=_grasp_probe)


def _parser_bench(sub) -> None:
    """`inhand bench`."""
    bench = sub.add_parser("bench", help="benchmarks (print JSON with --json)")
    bench.add_argument(
        "target",
        choices=[
            "sim",
            "env",
            "estimator",
            "train",
            "calibrate",
            "controller",
            "legibility",
            "gap-cost",
        ],
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--params", default=None)
    bench.add_argument("--steps", type=int, default=200, help="policy steps per timed block")
    bench.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats per setting, the median reported (default 7; gap-cost 1: minutes each)",
    )
    bench.add_argument(
        "--num-envs", type=int, nargs="+", default=[1, 12, 64, 256], help="env: batch sizes"
    )
    bench.add_argument(
        "--env-steps", type=int, default=4096, help="env: environment steps per timed block"
    )
    bench.add_argument("--pool-size", type=int, default=32, help="env: grasped variants")
    bench.add_argument(
        "--collectors",
        type=int,
        nargs="+",
        default=None,
        help="train: collect in N worker processes (each N measured beside the default)",
    )
    bench.add_argument(
        "--ray", default=None, help="train: collect on Ray workers at this address (or local)"
    )
    bench.add_argument(
        "--workers", type=int, nargs="+", default=None, help="train, with --ray: worker counts"
    )
    bench.add_argument("--batches", type=int, default=5, help="train: timed batches per setting")
    bench.add_argument(
        "--durations",
        type=float,
        nargs="+",
        default=[15.0, 30.0, 60.0],
        help="gap-cost: recording lengths, s (four 100 Hz presses of each; default: %(default)s)",
    )
    bench.set_defaults(func=_bench)


def _parser_estimate(sub) -> None:
    """`inhand estimate`."""
    estimate = sub.add_parser("estimate", help="the tactile estimator against ground truth")
    estimate.add_argument("--json", default=None, help="write the report here")
    estimate.add_argument("--plot", default=None, help="a Fig. 6-style PNG")
    estimate.add_argument("--params", default=None)
    estimate.add_argument(
        "--steps",
        type=int,
        default=None,
        help="policy steps per episode (default: 200 scripted, the whole stroke on the policy)",
    )
    estimate.add_argument(
        "--scenarios",
        nargs="+",
        default=None,
        help="nominal contact_loss spikes randomized on_policy on_policy_randomized (default: all)",
    )
    estimate.add_argument("--quiet", action="store_true", help="no progress bar")
    estimate.set_defaults(func=_estimate)


def _parser_train(sub) -> None:
    """`inhand train`."""
    from writing_rl.learn.config import PRESETS

    train = sub.add_parser("train", help="PPO training (the main job)")
    train.add_argument("--run", default=None, help="run folder (default: runs/train-PRESET)")
    train.add_argument(
        "--preset",
        default=None,
        choices=list(PRESETS),
        help="the settings the options change (default: default; the defaults shown below "
        "are the default preset's; raw_sp and compliant_sp: the ablation's variants, "
        "`inhand ablation`)",
    )
    train.add_argument(
        "--resume",
        default=None,
        metavar="RUN",
        help="continue a killed run (with --total-frames: train a finished one on)",
    )
    train.add_argument("--params", default=None, help="JSON parameter file")
    train.add_argument(
        "--init-from",
        default=None,
        metavar="CKPT",
        help="a new run starts from this checkpoint's networks (fine-tuning)",
    )
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_train_options(train)
    train.set_defaults(func=_train)


def _parser_evaluate(sub) -> None:
    """`inhand evaluate`."""
    from writing_rl.task.strokes import GLYPH_SIZE

    evaluate = sub.add_parser("evaluate", help="a policy on Table I's shapes, digits, text")
    evaluate.add_argument(
        "checkpoint", nargs="?", default=None, help="(default: the shipped policy)"
    )
    evaluate.add_argument(
        "--json",
        default=None,
        help="also writes .md and .png beside it (default: beside the checkpoint; for the "
        "shipped policy runs/evaluate-shipped/evaluate.json)",
    )
    evaluate.add_argument(
        "--text", default="hello 42", help="written glyph by glyph (default: %(default)s)"
    )
    evaluate.add_argument(
        "--size",
        type=float,
        default=1000.0 * GLYPH_SIZE,
        help="the text's glyph (cap) height, mm (default: %(default)s)",
    )
    evaluate.add_argument(
        "--episodes",
        type=int,
        default=1,
        help="each digit this many times, each with its own sensor noise; the JSON and the "
        "table add per-digit counts and medians (default: %(default)s)",
    )
    evaluate.add_argument(
        "--glyph-speed",
        type=float,
        default=None,
        help="mm/s along the digits and the text (default: the pace the policy trained its "
        "glyphs at; the shapes keep theirs); give --json too, or it replaces the run's own "
        "evaluate.json",
    )
    evaluate.add_argument(
        "--arm-follow",
        type=float,
        default=None,
        help="the text's writer: the share (0-1) of each glyph along the line the arm carries "
        "(default: writing_rl.learn.write.ARM_FOLLOW, 0.3; 0: as before 24 December)",
    )
    evaluate.add_argument("--quiet", action="store_true")
    evaluate.set_defaults(func=_evaluate)


def _parser_ablation(sub) -> None:
    """`inhand ablation`."""
    from writing_rl.learn.ablation import STROKES

    abl = sub.add_parser(
        "ablation", help="the paper's ablation: Raw SP, Compliant SP and full, trained alike"
    )
    abl.add_argument(
        "--root",
        default="runs/ablation",
        help="the runs, one folder per variant and seed: ROOT/<preset>-seed<k> "
        "(default: %(default)s)",
    )
    abl.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    abl.add_argument(
        "--frames",
        type=int,
        default=1_000_000,
        help="each run's budget, for --train and --commands (default: %(default)s)",
    )
    abl.add_argument("--strokes", nargs="+", default=list(STROKES))
    abl.add_argument(
        "--init-from",
        default=None,
        help="every variant starts from this checkpoint (e.g. the shipped writer), as the paper "
        "fine-tunes its SP variants; default: from scratch",
    )
    abl.add_argument(
        "--critic-warmup-frames",
        type=int,
        default=262144,
        help="with --init-from: frames in which only the fresh critic learns "
        "(default: %(default)s)",
    )
    abl.add_argument(
        "--train", action="store_true", help="train the missing runs first (hours on 2 cores)"
    )
    abl.add_argument("--commands", action="store_true", help="print the training commands and stop")
    abl.add_argument(
        "--json",
        default="runs/ablation/ablation.json",
        help="also writes .md and .png beside it (default: %(default)s)",
    )
    abl.add_argument("--quiet", action="store_true")
    abl.set_defaults(func=_ablation)


def _parser_tools(sub) -> None:
    """`inhand tools`."""
    from writing_rl.learn.tool_sweep import PROPERTIES

    tools = sub.add_parser(
        "tools", help="the policy zero-shot on other pens: radius, length, mass, frictions"
    )
    tools.add_argument("checkpoint", nargs="?", default=None, help="(default: the shipped policy)")
    tools.add_argument(
        "--json",
        default="runs/tools/tools.json",
        help="also writes .md and one PNG per property beside it (default: %(default)s)",
    )
    tools.add_argument(
        "--episodes",
        type=int,
        default=9,
        help="per stroke and value (default: %(default)s; with 3 a ratio moves by +-30%% "
        "between runs)",
    )
    tools.add_argument(
        "--properties",
        nargs="+",
        default=list(PROPERTIES),
        choices=PROPERTIES,
        help="the pen's properties to sweep (default: all)",
    )
    tools.add_argument(
        "--steps",
        nargs="+",
        type=float,
        default=None,
        help="values in randomization half-widths from nominal (default: -1.5 -1 -0.5 0.5 1 1.5)",
    )
    tools.add_argument(
        "--no-combinations",
        dest="combinations",
        action="store_false",
        help="skip the combined pens (short heavy, long light, slippery)",
    )
    tools.add_argument("--quiet", action="store_true")
    tools.set_defaults(func=_tools)


def _parser_write(sub) -> None:
    """`inhand write`."""
    from writing_rl.task.strokes import GLYPH_SIZE

    write = sub.add_parser(
        "write",
        help="the hand writes TEXT in simulation, glyph by glyph, the arm moving along the line",
    )
    write.add_argument("text")
    write.add_argument(
        "--size",
        type=float,
        default=1000.0 * GLYPH_SIZE,
        help="glyph (cap) height, mm (default: %(default)s)",
    )
    write.add_argument(
        "--speed",
        type=float,
        default=None,
        help="mm/s along each glyph (default: the speed the policy trained its glyphs at)",
    )
    write.add_argument(
        "--arm-follow",
        type=float,
        default=None,
        help="share (0-1) of each glyph's width along the line that the arm carries while the "
        "fingers write it (default: writing_rl.learn.write.ARM_FOLLOW, 0.3; 0: the arm moves "
        "only between glyphs)",
    )
    write.add_argument(
        "--line-mm",
        type=float,
        default=None,
        help="the longest line, mm: longer text wraps to the next line (default: what the "
        "arm's wrist stage reaches along a line, writing_rl.learn.write.LINE_WIDTH, 145 mm)",
    )
    write.add_argument(
        "--slide-limit-mm",
        type=float,
        default=25.0,
        help="how far the grasp may slide on the pen before the text stops as dropped, mm "
        "(default: %(default)s, writing_rl.learn.write.SLIDE_LIMIT; training ends a stroke at "
        "10 mm)",
    )
    write.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the simulation's seed: the touch sensors' noise (default: %(default)s)",
    )
    write.add_argument("--checkpoint", default=None, help="(default: the shipped policy)")
    write.add_argument("--out", default="runs/write.png")
    write.add_argument("--quiet", action="store_true")
    write.set_defaults(func=_write)


def _parser_record_sim(sub) -> None:
    """`inhand record-sim`."""
    rec = sub.add_parser("record-sim", help="a recording from the simulator")
    rec.add_argument("kind", choices=["joint", "tactile"])
    rec.add_argument("--out", required=True, help=".npz file")
    rec.add_argument(  # calibration.record_sim.SIGNALS (not imported here: a fast --help)
        "--signal",
        default="step",
        choices=["step", "triangle", "sine", "chirp", "staircase", "mixed", "slow"],
    )
    rec.add_argument("--params", default=None, help="the simulated hand's (true) parameters")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument(
        "--effect",
        action="append",
        metavar="NAME=VALUE",
        help="add a hidden library effect of the recording's subsystem (repeatable)",
    )
    rec.add_argument("--ar1", type=float, default=0.0, help="AR(1) coloured noise coefficient")
    rec.add_argument(
        "--pattern",
        default="even",
        choices=["even", "gap", "point"],
        help="tactile: even presses, the gap workflow's presses with holds and patches, or "
        "those with a point indenter's pins instead of the patches (crosstalk alone lights "
        "a pin's neighbours)",
    )
    rec.add_argument(
        "--sensor-seed", type=int, default=0, help="tactile: the sensor's per-taxel draws"
    )
    rec.set_defaults(func=_record_sim)


def _parser_calibrate(sub) -> None:
    """`inhand calibrate`."""
    cal = sub.add_parser("calibrate", help="fit the simulator to recordings")
    cal.add_argument("kind", choices=["tactile", "joints"])
    cal.add_argument("recordings", nargs="+")
    cal.add_argument("--out", required=True, help="calibration file (JSON; merged if present)")
    cal.add_argument("--params", default=None, help="the starting parameters")
    cal.add_argument(
        "--grouping", default="per_group", choices=["per_group", "per_joint", "shared"]
    )
    cal.add_argument(
        "--generations", type=int, default=150, help="joints: CMA-ES generations at most"
    )
    cal.add_argument(
        "--polish",
        default="none",
        choices=["none", "lm"],
        help="joints: finish CMA-ES with least squares (lm: mujoco.minimize)",
    )
    cal.add_argument(
        "--popsize", type=int, default=None, help="joints: CMA-ES population (default 4 + 3 ln n)"
    )
    cal.add_argument("--threads", type=int, default=2, help="joints: MuJoCo threads per rollout")
    cal.add_argument("--plot", default=None, help="joints: PNG of responses before and after")
    cal.add_argument("--quiet", action="store_true")
    cal.set_defaults(func=_calibrate)


def _parser_export(sub) -> None:
    """`inhand export`."""
    exp = sub.add_parser("export", help="the policy as ONNX and TorchScript, with a manifest")
    exp.add_argument("checkpoint", nargs="?", default=None, help="(default: the shipped one)")
    exp.add_argument("--out", required=True)
    exp.set_defaults(func=_export)


def _parser_average(sub) -> None:
    """`inhand average`."""
    avg = sub.add_parser(
        "average",
        help="one policy from the mean of the weights of fine-tunes of one parent (a model soup)",
    )
    avg.add_argument("checkpoints", nargs="+", help="two or more checkpoints of one network")
    avg.add_argument("--out", required=True, help="folder for policy.torchrl and config.json")
    avg.add_argument("--history", default="", help="how the sources came to be (in config.json)")
    avg.add_argument(
        "--weights",
        nargs="+",
        type=float,
        default=None,
        help="one non-negative weight per checkpoint, normalized to sum to 1 (default: equal; "
        "3 1: 3/4 of the first, 1/4 of the second)",
    )
    avg.set_defaults(func=_average)


def _parser_replay(sub) -> None:
    """`inhand replay`."""
    rep = sub.add_parser("replay", help="the exported controller in closed loop in simulation")
    rep.add_argument("export_dir")
    rep.add_argument("--stroke", default="circle_small")
    rep.add_argument("--backend", default="onnx", choices=["onnx", "torchscript", "eager"])
    rep.add_argument(
        "--seed", type=int, default=None, help="(default: the episode inhand evaluate runs)"
    )
    rep.set_defaults(func=_replay)


def _parser_gap(sub) -> None:
    """`inhand gap`."""
    gap = sub.add_parser("gap", help="find the effect the simulator is missing")
    gap.add_argument(
        "recordings",
        nargs="+",
        help="joint-response and/or tactile-press .npz (per subsystem: the last is the "
        "untouched test trial, the one before it validates, the rest fit)",
    )
    gap.add_argument("--out", required=True, help="folder for report.json, report.md, PNGs")
    gap.add_argument("--params", default=None, help="the current model (a calibration file)")
    gap.add_argument("--max-effects", type=int, default=3, help="per subsystem (default: 3)")
    gap.add_argument(
        "--gain-prior-sd",
        type=float,
        default=0.25,  # calibration.gap.GAIN_PRIOR_LOG_SD (not imported here: a fast --help)
        help="how well the given servo gains are known: 1 sd on a log scale (0.25: about 25%%)",
    )
    gap.add_argument("--quiet", action="store_true")
    gap.set_defaults(func=_gap)


def _parser_gap_benchmark(sub) -> None:
    """`inhand gap-benchmark`."""
    gapb = sub.add_parser("gap-benchmark", help="the gap workflow's test protocol")
    gapb.add_argument("--seeds", type=int, default=5)
    gapb.add_argument(
        "--first-seed", type=int, default=0, help="seeds FIRST .. FIRST + SEEDS - 1 (default: 0)"
    )
    gapb.add_argument("--scenarios", nargs="+", default=None, help="(default: all)")
    gapb.add_argument("--jobs", type=int, default=1, help="processes (one per core)")
    gapb.add_argument("--quiet", action="store_true", help="no progress bar")
    protocol = gapb.add_mutually_exclusive_group()
    protocol.add_argument(
        "--blind",
        dest="told",
        action="store_false",
        help="(the default) draw each seed's noise (1-4 mrad or mV, white or coloured) and gain "
        "error (5-20%%), and tell the workflow only a user's 20%% prior on the gains",
    )
    protocol.add_argument(
        "--told",
        dest="told",
        action="store_true",
        help="the told protocol: each case's own noise and gain error (up to 10%%), both told "
        "to the workflow (the goldens' protocol)",
    )
    gapb.add_argument("--json", action="store_true", help="one line of JSON")
    gapb.add_argument(
        "--merge",
        nargs="+",
        metavar="JSON",
        default=None,
        help="join earlier runs over different seeds into one table (runs nothing)",
    )
    gapb.add_argument("--markdown", metavar="MD", default=None, help="also write the table here")
    gapb.set_defaults(func=_gap_benchmark, told=False)


def _parser_strokes(sub) -> None:
    """`inhand strokes`."""
    strokes = sub.add_parser("strokes", help="plot target strokes to a PNG")
    strokes.add_argument(
        "names", nargs="*", help="shapes, digits 0-9 or text:<string> (default: shapes, digits)"
    )
    strokes.add_argument("--out", default="docs/strokes.png", help="(default: %(default)s)")
    strokes.set_defaults(func=_strokes)


SUBCOMMANDS = (
    _parser_sim_demo,
    _parser_grasp_probe,
    _parser_bench,
    _parser_estimate,
    _parser_train,
    _parser_evaluate,
    _parser_write,
    _parser_tools,
    _parser_ablation,
    _parser_record_sim,
    _parser_calibrate,
    _parser_export,
    _parser_average,
    _parser_replay,
    _parser_gap,
    _parser_gap_benchmark,
    _parser_strokes,
)
"""Each adds its subcommand's parser (options and handler) to the subparsers."""


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="inhand", description="A three-finger hand that writes with a pen using touch alone."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import os

    # torchrl logs to stdout at INFO on import: keep stdout machine-readable (JSON)
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    args = make_parser().parse_args(argv)
    try:
        return args.func(args)
    except InhandError as e:
        print(f"inhand: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
