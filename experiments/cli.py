"""The ``jaxrecon`` command line (also ``python -m experiments``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DEFAULT_INSTANCES = Path("..") / "shared" / "benchmarks" / "paper_instances.json"


def default_instances() -> Path:
    """The paper's instance file: $JAXRECON_INSTANCES, else ../shared/benchmarks/ from the repo."""
    env = os.environ.get("JAXRECON_INSTANCES")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parent.parent
    return repo / DEFAULT_INSTANCES


#: ``jaxrecon generate``'s default scenarios: the paper's nine, and with ``--ycb`` the three YCB ones.
PAPER_SCENARIOS = "5-1,5-2,5-3,8-1,8-2,8-3,11-1,11-2,11-3"
YCB_SCENARIOS = "ycb-5,ycb-8,ycb-11"

#: Compilations shorter than this are not written to the persistent cache, seconds (JAX's default is 1 s; most of
#: the planner's kernels compile faster than that, and all of them together take about 50 s).
JAX_CACHE_MIN_COMPILE_S = 0.05


def use_jax_cache(path: str | None) -> None:
    """Keep compiled JAX programs in the folder ``path`` across runs (JAX's persistent compilation cache), in this
    process and in the workers it starts (through ``JAX_COMPILATION_CACHE_DIR``); None: leave JAX as configured.
    The cache is trusted code: use a folder only you can write to."""
    if not path:
        return
    folder = Path(path).expanduser().resolve()
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(JAX_CACHE_MIN_COMPILE_S))
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
    )


def cmd_demo(args) -> int:
    """Run one trial (ours on 5-1-1 by default), print its actions and write its record, video and pictures."""
    use_jax_cache(args.jax_cache)
    from experiments.demo import run_demo
    from experiments.rerun_log import RerunMissing
    from experiments.run import RunError

    instances = args.instances or str(default_instances())
    try:
        result = run_demo(
            instances,
            instance=args.instance,
            algorithm=args.algorithm,
            seed=args.seed,
            out=args.out,
            video=not args.no_video,
            rerun_path=args.rerun,
            echo=lambda line: print(line, flush=True),
        )
    except (RunError, RerunMissing) as e:
        print(f"jaxrecon: {e}", file=sys.stderr)
        return 2
    return 0 if result.success else 1


def cmd_generate(args) -> int:
    """Generate instances following the paper's distribution (boxes and cylinders, or with ``--ycb`` YCB models)."""
    import dataclasses

    from sims.instances import save_instances

    default = YCB_SCENARIOS if args.ycb else PAPER_SCENARIOS
    scenarios = [s.strip() for s in (args.scenarios or default).split(",") if s.strip()]
    if args.ycb:
        from sims.generate_ycb import generate_ycb_instance_set

        result = generate_ycb_instance_set(seed=args.seed, scenarios=scenarios, per_scenario=args.per_scenario)
        command = (
            f"jaxrecon generate --ycb --seed {args.seed} --scenarios {','.join(scenarios)} "
            f"--per-scenario {args.per_scenario} --out {args.out}"
        )
        result = dataclasses.replace(result, meta={"command": command, **result.meta})
    else:
        from sims.generate import generate_instance_set

        result = generate_instance_set(seed=args.seed, scenarios=scenarios, per_scenario=args.per_scenario)
    save_instances(result, args.out)
    print(f"wrote {len(result.instances)} instances to {args.out}")
    return 0


def cmd_bench(args) -> int:
    """Run benchmarks, ours beside a peer, and print the results."""
    from experiments.bench import run

    path = Path(args.instances) if args.instances else default_instances()
    results = run(args.suite, path, repeats=args.repeats)
    if args.json:
        print(json.dumps(results))
    else:
        for name, r in results.items():
            print(f"{name:28s} ours {r['ours_ms']:9.3f} ms   {r['peer']}: {r['peer_ms']:9.3f} ms   x{r['ratio']:.2f}")
    return 0


def cmd_run(args) -> int:
    """Run (or resume) a sweep of trials into ``--out``."""
    use_jax_cache(args.jax_cache)
    from experiments.run import run_sweep

    instances = args.instances or str(default_instances())
    try:
        summary = run_sweep(
            args.algorithms.split(","),
            instances,
            args.out,
            select=args.select,
            trials=args.trials,
            seed=args.seed,
            workers=args.workers,
            ray_address=args.ray,
            timeout_scale=args.timeout_scale,
            pin=not args.no_pin,
        )
    except KeyboardInterrupt:
        print(f"jaxrecon: interrupted; finished trials are kept in {args.out} (rerun to resume)", file=sys.stderr)
        return 130
    print(
        f"{summary['ran']} trials run ({summary['succeeded']} succeeded), {summary['skipped']} of "
        f"{summary['planned']} already in {summary['trials_file']}"
    )
    return 0


JAX_CACHE_HELP = "keep compiled JAX programs in DIR across runs (later runs skip most of the ~50 s of compilation)"


def cmd_report(args) -> int:
    """Table 1, Fig. 5 and the latency table from a sweep's trials."""
    from experiments.report import write_report

    paths = write_report(args.dir, args.out)
    for name, path in paths.items():
        print(f"  wrote {name}: {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrecon", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser(
        "demo",
        help="run one trial (ours on 5-1-1), print its actions, write summary.json, demo.mp4, reconstruction.png",
        description="Run one trial under its scenario's timeout, print one line per action and write the trial "
        "record (summary.json), the camera's video of the robot at work (demo.mp4) and a picture of the "
        "reconstructed objects (reconstruction.png). Exit code 0 when the trial succeeded, 1 when it failed.",
    )
    demo.add_argument("--instance", default="5-1-1", help="instance name (default 5-1-1)")
    demo.add_argument("--instances", default=None, help="instance file or generated:SEED (default: the paper's)")
    demo.add_argument("--algorithm", default="ours", help="ours, random, greedy or module:function (default ours)")
    demo.add_argument("--seed", type=int, default=0, help="the trial's seed (default 0)")
    demo.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    demo.add_argument("--no-video", action="store_true", help="do not record the video (frames cost ~8 ms each)")
    demo.add_argument("--rerun", default=None, metavar="FILE", help="also write a rerun recording (.rrd) to FILE")
    demo.add_argument("--jax-cache", default=None, metavar="DIR", help=JAX_CACHE_HELP)
    demo.set_defaults(func=cmd_demo)

    gen = sub.add_parser(
        "generate",
        help="generate instances following the paper's distribution (--ycb: scenes of YCB models)",
        description="Write an instance file of random scenes whose object 0 starts hidden behind object 1: boxes and "
        "cylinders in the paper's scenarios n-k, or with --ycb distinct YCB models in scenarios ycb-n "
        "(sims.generate_ycb).",
    )
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument(
        "--scenarios",
        default=None,
        help=f"comma-separated scenarios n-k, or ycb-n with --ycb (default: {PAPER_SCENARIOS}; with --ycb "
        f"{YCB_SCENARIOS})",
    )
    gen.add_argument("--ycb", action="store_true", help="scenes of YCB models (sims.generate_ycb) instead of boxes")
    gen.add_argument("--per-scenario", type=int, default=10)
    gen.add_argument("--out", required=True, help="instance file to write")
    gen.set_defaults(func=cmd_generate)
    bench = sub.add_parser("bench", help="benchmarks, ours beside a peer (medians)")
    bench.add_argument("suite", nargs="?", default="all", help="world, perception, planning or all (default all)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--repeats", type=int, default=50)
    bench.add_argument("--instances", default=None, help="instance file (default: the paper's)")
    bench.set_defaults(func=cmd_bench)

    run = sub.add_parser("run", help="run (or resume) trials: algorithms x instances x seeds, under the timeouts")
    run.add_argument("--algorithms", required=True, help="comma-separated: ours, random, greedy or module:function")
    run.add_argument("--instances", default=None, help="instance file or generated:SEED (default: the paper's)")
    run.add_argument("--select", default=None, help="comma-separated instance names (5-1-1) or scenarios (5-1)")
    run.add_argument("--trials", type=int, default=1, help="trials per algorithm and instance (default 1)")
    run.add_argument("--seed", type=int, default=0, help="seed of trial 0; trial k has seed + k (default 0)")
    run.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    run.add_argument(
        "--no-pin", action="store_true", help="do not give each local worker its own CPU (default: pinned, if enough)"
    )
    run.add_argument("--ray", default=None, metavar="ADDRESS", help="run on the Ray cluster at ADDRESS instead")
    run.add_argument("--out", required=True, help="output folder (trials.jsonl, sweep.json, logs/)")
    run.add_argument("--timeout-scale", type=float, default=1.0, help="multiplies the paper's timeouts (default 1)")
    run.add_argument("--jax-cache", default=None, metavar="DIR", help=JAX_CACHE_HELP)
    run.set_defaults(func=cmd_run)

    report = sub.add_parser("report", help="Table 1, Fig. 5 and the latency table from a sweep's trials")
    report.add_argument("dir", help="a sweep's output folder (holding trials.jsonl)")
    report.add_argument("--out", default=None, help="where to write the report (default: DIR)")
    report.set_defaults(func=cmd_report)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the user chose otherwise
    args = build_parser().parse_args(argv)
    from sims.generate import GenerationError
    from sims.instances import InstanceError

    try:
        return args.func(args)
    except (InstanceError, GenerationError, KeyError, ValueError) as e:
        print(f"jaxrecon: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
