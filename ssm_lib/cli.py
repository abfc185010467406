"""The ``ssm`` command line: a thin layer, each verb parses its arguments and calls the library."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--units", choices=["mm", "cm", "m"], default=None,
                   help="units of the meshes (default: refuse sizes that look like m or cm)")
    p.add_argument("--keep-largest", action="store_true",
                   help="keep the largest component of a mesh with several (with a warning)")
    p.add_argument("--distal-cut", default="auto",
                   help="crop whole aortas: 'auto' (above the first abdominal branch), 'none', "
                        "or a length in mm along the centerline from the root")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel worker processes (default: one per core)")
    p.add_argument("--out", type=Path, default=None,
                   help="write each opened mesh as <out>/<sample>.vtp with its ends in "
                        "<sample>.ends.json")


def _ingest_kwargs(args) -> dict:
    cut = args.distal_cut
    cut = None if cut == "none" else (cut if cut == "auto" else float(cut))
    return {"units": args.units, "keep_largest": args.keep_largest, "distal_cut": cut}


def _report(done, failed, out: Path | None) -> int:
    from ssm_lib.ingest import summary_table
    from ssm_lib.mesh_io import write_mesh

    print(summary_table(done, failed))
    if out is not None:
        for sid, res in done.items():
            write_mesh(res.mesh, out / f"{sid}.vtp")
            (out / f"{sid}.ends.json").write_text(json.dumps(
                {"sample": sid, "ends": [e.to_dict() for e in res.aorta.ends],
                 "notes": res.aorta.notes}, indent=1, sort_keys=True))
        print(f"wrote {len(done)} opened meshes to {out}")
    return 0 if done else 1


def cmd_run(args) -> int:
    """The main job. Today: build the cohort (synthetic by default) and ingest it."""
    from ssm_lib.ingest import ingest_folder, ingest_synthetic

    kw = _ingest_kwargs(args)
    if args.cohort:
        done, failed = ingest_folder(args.cohort, workers=args.workers, progress=True, **kw)
    else:
        done, failed = ingest_synthetic(args.synthetic, seed=args.seed, ends=args.ends,
                                        workers=args.workers, progress=True, **kw)
    return _report(done, failed, args.out)


def cmd_ingest(args) -> int:
    """Ingest mesh files or folders and print what was found in each."""
    from ssm_lib.ingest import _run

    jobs = []
    for path in args.paths:
        if path.is_dir():
            from ssm_lib.mesh_io import list_meshes

            jobs += [("file", p, _ingest_kwargs(args)) for p in list_meshes(path)]
        else:
            jobs.append(("file", path, _ingest_kwargs(args)))
    done, failed = _run(jobs, args.workers, progress=len(jobs) > 1)
    return _report(done, failed, args.out)


def cmd_synth(args) -> int:
    """Write the synthetic cohort (meshes with their ground truth) to a folder."""
    from ssm_lib import synthetic
    from ssm_lib.mesh_io import write_mesh

    params = synthetic.cohort_params(args.n, seed=args.seed, ends=args.ends)
    for p, sid in zip(params, synthetic.sample_ids(args.n)):
        aorta = synthetic.make_aorta(p, sid)
        write_mesh(aorta.to_polydata(), args.out / f"{sid}.vtp")
        (args.out / f"{sid}.truth.json").write_text(aorta.ground_truth_json())
        print(f"{sid}: {aorta.mesh.n_points} vertices, {p.variant}, "
              f"{len(aorta.ostia)} ostia")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ssm", description="Statistical shape models of the thoracic aorta with its head "
        "vessels (GSDF). Each verb has its own --help.")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("run", help="run the main job on a cohort (default: the synthetic one)",
                       description=cmd_run.__doc__)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--cohort", type=Path, help="a folder of meshes (VTP, VTK, STL, PLY, OBJ)")
    src.add_argument("--synthetic", type=int, default=24, metavar="N",
                     help="the synthetic cohort of N aortas (default 24)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic cohort")
    p.add_argument("--ends", choices=["open", "closed"], default="open",
                   help="synthetic vessel ends: open or flat-capped")
    _add_ingest_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("ingest", help="validate and open meshes, name their ends",
                       description=cmd_ingest.__doc__)
    p.add_argument("paths", nargs="+", type=Path, help="mesh files or folders of meshes")
    _add_ingest_options(p)
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("synth", help="write the synthetic cohort with its ground truth",
                       description=cmd_synth.__doc__)
    p.add_argument("--n", type=int, default=24, help="number of aortas (default 24)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--ends", choices=["open", "closed"], default="open")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ssm {args.verb}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
