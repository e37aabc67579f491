"""``lapsim scenes [NAME...]``: every scene with its robot, actuated DOF, actuators, bodies and timestep."""

from __future__ import annotations

import argparse

COLUMNS = ["scene", "robot", "actuated_dof", "actuators", "bodies", "timestep_s", "description"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help="only these scenes (default: all)")


def run(args: argparse.Namespace) -> int:
    from lapsim.report import print_table
    from lapsim.sim.report import scene_table

    print_table(scene_table(args.names or None), COLUMNS)
    return 0
