"""The ``jaxrecon`` command line (also ``python -m experiments``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

DEFAULT_INSTANCES = Path("..") / "shared" / "benchmarks" / "paper_instances.json"


def default_instances() -> Path:
    """The paper's instance file: $JAXRECON_INSTANCES, else ../shared/benchmarks/ from the repo."""
    env = os.environ.get("JAXRECON_INSTANCES")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parent.parent
    return repo / DEFAULT_INSTANCES


def _load(path: str | None):
    from sims.instances import load_instances

    p = Path(path) if path else default_instances()
    if not p.exists():
        raise SystemExit(f"jaxrecon: instance file {p} not found (pass --instances FILE)")
    return load_instances(p)


def cmd_demo(args) -> int:
    """Render an instance from the paper's camera and write its pictures."""
    from experiments.pictures import save_observation
    from sims.world import World

    instances = _load(args.instances)
    instance = instances.get(args.instance)
    world = World(instance, instances.shelf, instances.camera)
    try:
        t0 = time.perf_counter()
        obs = world.observe(rgb=True)
        render_s = time.perf_counter() - t0
        out = Path(args.out)
        paths = save_observation(obs, out)
        visible = world.truth.visible_pixels()
        summary = {
            "instance": instance.name,
            "n_objects": instance.n_objects,
            "level": instance.level,
            "visible_pixels": [int(v) for v in visible],
            "hidden_objects": [int(i) for i, v in enumerate(visible) if v == 0],
            "render_s": render_s,
            "files": {k: str(v) for k, v in paths.items()},
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    finally:
        world.close()
    print(f"{instance.name}: {instance.n_objects} objects, hidden at the start: {summary['hidden_objects']}")
    for k, v in paths.items():
        print(f"  wrote {v}")
    return 0


def cmd_generate(args) -> int:
    """Generate instances following the paper's distribution."""
    from sims.generate import generate_instance_set
    from sims.instances import save_instances

    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrecon", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="render an instance and write the camera's pictures")
    demo.add_argument("--instance", default="5-1-1", help="instance name (default 5-1-1)")
    demo.add_argument("--instances", default=None, help="instance file (default: the paper's)")
    demo.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    demo.set_defaults(func=cmd_demo)

    gen = sub.add_parser("generate", help="generate instances following the paper's distribution")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument(
        "--scenarios",
        default="5-1,5-2,5-3,8-1,8-2,8-3,11-1,11-2,11-3",
        help="comma-separated scenarios n-k (default: all nine)",
    )
    gen.add_argument("--per-scenario", type=int, default=10)
    gen.add_argument("--out", required=True, help="instance file to write")
    gen.set_defaults(func=cmd_generate)
    bench = sub.add_parser("bench", help="benchmarks, ours beside a peer (medians)")
    bench.add_argument("suite", nargs="?", default="all", help="world, perception, planning or all (default all)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--repeats", type=int, default=50)
    bench.add_argument("--instances", default=None, help="instance file (default: the paper's)")
    bench.set_defaults(func=cmd_bench)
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
