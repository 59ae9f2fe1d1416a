"""The ``quadcosim`` command."""

from __future__ import annotations

import argparse
import sys


def _fmu_build(args: argparse.Namespace) -> int:
    from quadcosim.fmu import BuildError, build_fmu

    try:
        path = build_fmu(args.output, binary=not args.sources_only, force=args.force)
    except BuildError as e:
        print(f"quadcosim fmu build: {e}", file=sys.stderr)
        return 1
    print(path)
    return 0


def _fmu_info(args: argparse.Namespace) -> int:
    from quadcosim.fmu import REALS, build_fmu, value_references

    print(f"FMU: {build_fmu()}")
    vrs = value_references()
    for v in REALS:
        if v.causality in ("input", "output", "parameter"):
            print(f"  {v.causality:9s} {v.name:12s} vr={vrs[v.name]:<3d} [{v.unit}] "
                  f"{v.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from quadcosim import __version__

    p = argparse.ArgumentParser(prog="quadcosim", description=__doc__)
    p.add_argument("--version", action="version", version=f"quadcosim {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fmu = sub.add_parser("fmu", help="build or describe the plant FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build Quadrotor.fmu (cached by source hash)")
    b.add_argument("-o", "--output", metavar="PATH",
                   help="write the .fmu here (a file or a folder); default: print the "
                        "cached FMU's path")
    b.add_argument("--sources-only", action="store_true",
                   help="write a source FMU without a binary, for other platforms")
    b.add_argument("--force", action="store_true", help="rebuild even if cached")
    b.set_defaults(func=_fmu_build)
    i = fsub.add_parser("info", help="list the FMU's variables")
    i.set_defaults(func=_fmu_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
