"""`selfcal bench accuracy` (the paper's Table II) and `selfcal bench sweep` (its Fig. 5 and Table I);
the work is in bench_runs."""

from __future__ import annotations

from selfcal_core.drivers import DRIVERS

from ..wire.runspec import UsageError
from .common import parse_set

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: `bench accuracy` (the paper's Table II), `bench sweep` (Fig. 5)")
    b = p.add_subparsers(dest="bench", required=True)
    a = b.add_parser("accuracy", help="calibrate every object x seed, tabulate errors against the paper's")
    a.add_argument("--objects", default="table,shelf,nightstand,winerack,beanbag")
    a.add_argument("--seeds", type=int, default=5, help="seeds 1..N per object (default 5)")
    a.add_argument("--driver", default="mujoco", choices=list(DRIVERS))
    a.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key, for every run")
    a.add_argument("--jobs", type=int, default=1, help="runs at a time (each its own process)")
    a.add_argument("--out", default="bench/accuracy", help="output folder; an interrupted bench resumes there")
    w = b.add_parser("sweep", help="one parameter over its values, re-estimating an accuracy bench's recorded runs "
                                   "(the paper's Fig. 5 and Table I)")
    w.add_argument("--param", metavar="NAME[=V1,V2,...]",
                   help="sdf_resolution, ee_points, sigma_p (default values: the paper's) or any config key with "
                        "its values, e.g. filter.delta_p=0.002,0.005")
    w.add_argument("--from", dest="source", default="bench/accuracy",
                   help="the accuracy bench's folder, or a sweep pack (.npz) from --pack")
    w.add_argument("--pack", metavar="FILE.npz", help="instead: write what the sweep needs of the recordings (events' "
                                                      "Gamma(q), meshes, P^e) for a machine with numpy, warp and "
                                                      "trimesh only, then run the sweep there with --from FILE.npz")
    w.add_argument("--objects", default="table,shelf,nightstand,winerack,beanbag")
    w.add_argument("--seeds", type=int, default=5, help="seeds 1..N per object (default 5)")
    w.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: each recorded run's)")
    w.add_argument("--jobs", type=int, default=1, help="replays at a time (each its own process)")
    w.add_argument("--out", help="output folder (default bench/sweep-NAME); an interrupted sweep resumes there")


def run(args) -> int:
    from .bench_runs import SWEEPS, accuracy, sweep

    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    say = lambda m: print(m, flush=True)  # noqa: E731
    if args.bench == "accuracy":
        parse_set(args.set)  # refused here, not once per run
        summary = accuracy(objects, args.seeds, args.driver, args.set, args.jobs, args.out, say)
        return 0 if all(s["failed"] == 0 for s in summary.values()) else 1
    if args.pack:
        from .bench_runs import write_pack

        write_pack(args.source, objects, args.seeds, args.pack, say)
        return 0
    if not args.param:
        raise UsageError("bench sweep: --param NAME[=V1,V2,...] is required (or --pack FILE)")
    name, sep, raw = args.param.partition("=")
    if not sep and name not in SWEEPS:
        raise UsageError(f"--param {args.param!r}: expected one of {', '.join(SWEEPS)} or KEY=V1,V2,...")
    key = SWEEPS[name][0] if name in SWEEPS else name
    values = [parse_set([f"{key}={v}"]).popitem()[1] for v in raw.split(",")] if sep else SWEEPS[name][1]
    from selfcal_core.config import CalibrationConfig, ConfigError

    try:  # a bad key or value is refused before any replay
        for v in values:
            CalibrationConfig().replace(**{key: v})
    except ConfigError as exc:
        raise UsageError(f"--param {args.param!r}: {exc}") from None
    summary = sweep(name, values, args.source, objects, args.seeds, args.jobs, args.out or f"bench/sweep-{name}",
                    args.device, say)
    return 0 if all(s["failed"] == 0 for s in summary) else 1
