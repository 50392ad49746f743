"""Command-line interface: ``wm-casadi run | eom | ...``.

Bad input (unknown keys, values out of range, missing files) prints one line
``wm-casadi: error: <message>`` and exits with code 2 before anything is written.
A continuation that stops early writes what it computed and exits with code 1.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import ConfigError


def _default_out(config_path: str, sub: str = "") -> Path:
    stem = Path(config_path).stem
    return Path("out") / (f"{stem}{sub}")


def cmd_run(args) -> int:
    from .config import load_config
    from .run import run, write_run

    cfg = load_config(args.config, args.set)
    result = run(cfg, progress=args.progress)
    out = Path(args.out) if args.out else _default_out(args.config)
    write_run(result, out, plots=False if args.no_plots else None)
    s = result.summary
    print(f"{len(result.response)} points, {len(s['folds'])} folds, "
          f"{s['solver']['wall_time_s']:.2f} s continuation -> {out}")
    for k in ("F_total", "F_peak") + tuple(f"amp_{d}" for d in result.response.hb.model.dofs):
        if k in s["peaks"]:
            pk = s["peaks"][k]
            print(f"  max {k:<10s} = {pk['value']:.6g} at {pk['omega']:.4g} rad/s ({pk['rpm']:.1f} rpm)")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    if not result.success:
        print(f"wm-casadi: {result.response.message} (partial branch written)", file=sys.stderr)
        return 1
    return 0


def cmd_eom(args) -> int:
    import json

    from .config import load_config
    from .eom import eom_report, format_eom

    cfg = load_config(args.config, args.set)
    _, model = cfg.build()
    report = eom_report(model)
    if args.format == "json":
        from .io import _jsonable

        print(json.dumps(_jsonable(report), indent=2))
    else:
        print(format_eom(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wm-casadi", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp):
        sp.add_argument("config", help="TOML config file")
        sp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config key (repeatable)")

    r = sub.add_parser("run", help="frequency response by harmonic balance and arc-length continuation")
    common(r)
    r.add_argument("--out", help="output folder (default out/<config name>)")
    r.add_argument("--no-plots", action="store_true", help="skip PNG plots")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None, help="force a progress bar")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    r.set_defaults(func=cmd_run)

    e = sub.add_parser("eom", help="print the symbolic equations of motion, equilibrium and linearisation")
    common(e)
    e.add_argument("--format", choices=("text", "json"), default="text")
    e.set_defaults(func=cmd_eom)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"wm-casadi: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
