"""``lapd-model``: command-line access to the process model.

Subcommands::

    lapd-model steady  --power W --speed M_PER_S [--params FILE] [--json]
    lapd-model inverse --height M --temperature K [--params FILE]
                       [--box actuator|tightened] [--tightening 0.9] [--json]
    lapd-model check   FILE
    lapd-model map     --out DIR [--params FILE] [--tightening F]
    lapd-model settings MODULE.CLASS[=PREFIX] | FILE.yaml ...

Inputs are in SI units (W, m/s, m, K).  Exit status: 0 on success, 1 when
``inverse`` finds no feasible inputs, 2 on a configuration or usage error
(one line ``lapd-model: <message>`` on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

from lapd_model.validation import ConfigError

PROG = "lapd-model"


def _fail(message: str) -> int:
    print(f"{PROG}: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def _params(path):
    from lapd_model.parameters import load_model_parameters

    return load_model_parameters(path)


def _json_number(value: float):
    """Floats for JSON; NaN becomes null so that the output is strict JSON."""
    value = float(value)
    return value if math.isfinite(value) else None


def _cmd_steady(args) -> int:
    from lapd_model.steady_state import coupled_steady_state

    if not args.speed > 0.0:
        raise ConfigError(f"--speed = {args.speed!r}: must be > 0 m/s")
    params = _params(args.params)
    ss = coupled_steady_state(args.power, args.speed, params)
    if args.json:
        print(json.dumps({
            "height_m": float(ss.height_m),
            "temperature_K": float(ss.temperature_K),
            "power_W": float(args.power),
            "speed_m_per_s": float(args.speed),
        }))
    else:
        print(f"power        q = {args.power:g} W")
        print(f"speed        v = {args.speed * 1e3:g} mm/s")
        print(f"layer height H = {ss.height_m * 1e3:.5f} mm")
        print(f"temperature  T = {ss.temperature_K:.2f} K")
    return 0


def _tightened(box, factor: float):
    """``box`` shrunk by ``--tightening`` (the range is the one :meth:`InputBox.tightened` checks)."""
    try:
        return box.tightened(factor)
    except ValueError as exc:
        raise ConfigError(f"--tightening: {exc}") from None


def _cmd_inverse(args) -> int:
    from lapd_model.model import InputBox
    from lapd_model.steady_state import inverse_steady_state

    params = _params(args.params)
    box = InputBox.actuator(params)
    if args.box == "tightened":
        box = _tightened(box, args.tightening)
    result = inverse_steady_state(args.height, args.temperature, params, box)
    if args.json:
        print(json.dumps({
            "feasible": bool(result.feasible),
            "power_W": _json_number(result.power_W),
            "speed_m_per_s": _json_number(result.speed_m_per_s),
            "reason": result.reason,
        }))
    elif result.feasible:
        print(f"power q = {result.power_W:.3f} W")
        print(f"speed v = {result.speed_m_per_s * 1e3:.5f} mm/s")
    else:
        print(f"{PROG}: infeasible: {result.reason}", file=sys.stderr)
    return 0 if result.feasible else 1


def _cmd_check(args) -> int:
    _params(args.file)
    print(f"ok: {args.file}")
    return 0


def _cmd_map(args) -> int:
    from lapd_model.maps import write_operating_window_maps
    from lapd_model.model import InputBox

    params = _params(args.params)
    _tightened(InputBox.actuator(params), args.tightening)  # refused before any map is drawn
    for path in write_operating_window_maps(params, args.out, tightening=args.tightening):
        print(path)
    return 0


def _cmd_settings(args) -> int:
    from lapd_model.settings import file_sections, sections_named, settings_table

    sections = []
    for spec in args.classes:
        path = Path(spec)
        if path.suffix in (".yaml", ".yml"):
            if not path.is_file():
                raise ConfigError(f"{spec}: no such file")
            sections += file_sections(path.read_text(), spec)
        else:
            sections += sections_named([spec])
    print("\n".join(settings_table(sections)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``lapd-model``."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Steady state, inverse, parameter check and operating-window maps "
        "of the laser-cladding MIMO model (SI units).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add_params(p):
        p.add_argument("--params", metavar="FILE", default=None,
                       help="model parameter file (default: model_params.yaml in the config folder)")

    p = sub.add_parser("steady", help="coupled steady state H, T for constant power and speed")
    p.add_argument("--power", type=float, required=True, metavar="W", help="laser power q [W]")
    p.add_argument("--speed", type=float, required=True, metavar="M_PER_S", help="scanning speed v [m/s]")
    add_params(p)
    p.add_argument("--json", action="store_true", help="print a JSON object (SI units)")
    p.set_defaults(func=_cmd_steady)

    p = sub.add_parser("inverse", help="power and speed that hold a desired H, T")
    p.add_argument("--height", type=float, required=True, metavar="M", help="layer height H [m]")
    p.add_argument("--temperature", type=float, required=True, metavar="K", help="melt-pool temperature T [K]")
    add_params(p)
    p.add_argument("--box", choices=("actuator", "tightened"), default="actuator",
                   help="input box to search: actuator box U or tightened box V (default: actuator)")
    p.add_argument("--tightening", type=float, default=0.9, metavar="F",
                   help="tightening factor of V about the centre of U (default 0.9)")
    p.add_argument("--json", action="store_true", help="print a JSON object (SI units)")
    p.set_defaults(func=_cmd_inverse)

    p = sub.add_parser("check", help="validate a model parameter file")
    p.add_argument("file", metavar="FILE")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("map", help="write operating-window maps (PNG) and their JSON summary")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    add_params(p)
    p.add_argument("--tightening", type=float, default=0.9, metavar="F",
                   help="tightening factor of the box V drawn on the maps (default 0.9)")
    p.set_defaults(func=_cmd_map)

    p = sub.add_parser("settings", help="print the Markdown table of settings dataclasses (as in the docs)")
    p.add_argument("classes", nargs="+", metavar="MODULE.CLASS[=PREFIX] | FILE.yaml",
                   help="a dataclass of settings and the prefix of its keys, e.g. lapd_model.scenario.NoiseSection="
                        "plant.noise.; or a settings file (lapd_ws/config/*.yaml): the classes its '# settings:' "
                        "line names")
    p.set_defaults(func=_cmd_settings)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``lapd-model``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        return _fail(str(exc))


if __name__ == "__main__":
    sys.exit(main())
