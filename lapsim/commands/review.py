"""``lapsim review PATH --out FILE.rrd``: a Rerun recording of a set, a model or a scene
(:func:`lapsim.review.review`)."""

from __future__ import annotations

import argparse

from lapsim.review.content import review


def add_review_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``lapsim review`` (the lead adds the subparser; ``run_review`` is its handler)."""
    parser.add_argument("path", metavar="PATH",
                        help="a demonstration set folder, a model file (.npz) or a scene name")
    parser.add_argument("--out", required=True, metavar="FILE.rrd", help="the Rerun recording to write")
    parser.add_argument("--camera", action="store_true",
                        help="also log endoscope images (rendered offscreen; slow, off by default)")
    parser.add_argument("--camera-every", type=int, default=5, metavar="K",
                        help="with --camera: one image every K logged poses (default 5)")
    parser.add_argument("--demos", type=int, default=5, metavar="N",
                        help="review the first N demonstrations of a set (default 5; 0: all)")
    parser.add_argument("--scene", default=None, metavar="S",
                        help="the scene to draw (default: the set's recorded scene, or the robot's base scene)")
    parser.add_argument("--set", dest="demoset", default=None, metavar="DIR",
                        help="with a model: a demonstration set to overlay (and to run a recognizer on)")
    parser.add_argument("--no-verify", action="store_true",
                        help="skip the `rerun rrd verify` check of the written file")
    return parser


def run_review(args: argparse.Namespace) -> int:
    """Handler of ``lapsim review``: writes the recording, prints where it went; 0 on success."""
    n = None if args.demos == 0 else args.demos
    summary = review(args.path, args.out, camera=args.camera, camera_every=args.camera_every, n_demos=n,
                     scene=args.scene, demoset=args.demoset, verify=not args.no_verify)
    print(f"{summary['out']}: Rerun recording of the {summary['kind']} {args.path} "
          f"({summary['bytes'] / 1024:.0f} KiB, {summary['seconds']:.1f} s"
          f"{', verified' if not args.no_verify else ''}); open it with `rerun {summary['out']}`")
    return 0
