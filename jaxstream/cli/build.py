"""`jaxstream build`: a cluster LoD asset from a mesh (or the built-in procedural mesh), and
its per-level report."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .common import check_mesh_cache, lod_config
from .options import Help, build_options, force_option, ray_options, validate
from .outputs import REPORT_KEY, check_asset_out, check_report_out, write_text_atomic

__all__ = ["add_parser", "run"]


def add_parser(sub) -> argparse.ArgumentParser:
    b = sub.add_parser("build", help="build a cluster LoD asset from a mesh and print its per-level report",
                       formatter_class=Help)  # fmt: skip
    b.add_argument("meshes", nargs="*", metavar="mesh",
                   help="OBJ, PLY, STL, OFF, GLB or GLTF files, each built into its cache file (default: the built-in "
                   "procedural mesh)")  # fmt: skip
    b.add_argument("--out", help="save the asset here instead (default: for a mesh, its cache file next to it, "
                   "<mesh>.lod.npz; for the procedural mesh ./demo.lod.npz); missing folders are made")  # fmt: skip
    b.add_argument("--triangles", type=int, default=100_000, metavar="N", help="size of the procedural mesh, triangles")
    build_options(b)
    b.add_argument("--json", metavar="FILE", help="also write the report as JSON to this file")
    force_option(b, "an asset or build report")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    ray_options(b, sweep=False)
    b.set_defaults(run=run)
    return b


def run(args: argparse.Namespace) -> int:
    """Every mesh named in turn (each as `build_one`), or all at once on Ray (`--ray`)."""
    meshes = list(args.meshes)
    if len(meshes) > 1 or args.ray is not None:
        if args.out is not None or args.json is not None:
            raise ValueError("--out and --json take one mesh (several meshes, or --ray, build each into its cache file)")
        if not meshes:
            raise ValueError("--ray builds mesh files: name at least one")
    if args.ray is not None:
        return _build_on_ray(args, meshes)
    if len(meshes) <= 1:
        args.mesh = meshes[0] if meshes else None
        return build_one(args)
    validate(args)
    for mesh in meshes:  # each checked before any is built
        if not Path(mesh).is_file():
            from ..lod.meshio import load_mesh

            load_mesh(mesh)
    code = 0
    for mesh in meshes:
        args.mesh = mesh
        code = max(code, build_one(args))
    return code


def _build_on_ray(args: argparse.Namespace, meshes: list[str]) -> int:
    """One Ray task per mesh (`jaxstream.distributed.ray_build`): each writes its cache file
    under the key of a local build; one line per mesh, failures named."""
    from ..distributed import ray_build

    validate(args)
    config = lod_config(args)
    t0 = time.perf_counter()
    print(f"jaxstream build: {len(meshes)} mesh file(s) on Ray ({args.ray or 'a local instance'})", flush=True)
    outcomes = ray_build(meshes, config, rebuild=args.rebuild, address=args.ray or None, num_cpus=args.ray_cpus,
                         progress=not args.quiet, return_assets=False, max_retries=args.max_retries)  # fmt: skip
    failed = 0
    for o in outcomes:
        if o.ok:
            print(f"  {o.path}: {o.triangles:,} triangles, cache {o.cache} ({o.cache_path or 'not saved'}), "
                  f"{o.seconds:.2f} s on {o.worker}")  # fmt: skip
        else:
            failed += 1
            print(f"  {o.path}: failed: {o.error}", file=sys.stderr)
    print(f"{len(outcomes) - failed} of {len(outcomes)} built in {time.perf_counter() - t0:.1f} s")
    return 1 if failed else 0


def build_one(args: argparse.Namespace) -> int:
    """One mesh (`args.mesh`, or None: the procedural mesh): the asset, its report, its file."""
    from ..lod import build_lod
    from ..lod.assetio import build_lod_file, save_asset
    from ..lod.procedural import demo_mesh

    validate(args)
    inputs = [args.mesh]
    if args.mesh is not None and not Path(args.mesh).is_file():
        # As the mesh reader words it, before any output is checked.
        from ..lod.meshio import load_mesh

        load_mesh(args.mesh)
    out = args.out if args.out is not None else ("demo.lod.npz" if args.mesh is None else None)
    if out is not None:
        check_asset_out("--out", out, inputs, args.force)
    if args.json:
        check_report_out("--json", args.json, [*inputs, out], args.force)
    config = lod_config(args)
    if args.mesh is not None and args.out is None:
        check_mesh_cache(args.mesh, config)  # build_lod_file replaces a bad cache
    t0 = time.perf_counter()
    if args.mesh is None:
        print(f"jaxstream build: the built-in procedural mesh (a bumpy torus, {args.triangles:,} triangles)")
        asset = build_lod(*demo_mesh(args.triangles), config=config, progress=not args.quiet)
        how = "built"
    else:
        mesh = Path(args.mesh)
        print(f"jaxstream build: {mesh}")
        # One file: the cache next to the mesh (or in the user's cache folder), or --out alone.
        asset = build_lod_file(
            mesh, config=config, progress=not args.quiet, rebuild=args.rebuild, write_cache=args.out is None
        )
        cache = asset.build_info.get("cache")
        how = "loaded from cache" if cache == "hit" else "built"
        if cache:
            where = asset.build_info.get("cache_path")
            if where is None and args.out is not None:
                where = "no cache written: --out saves the asset alone"
            print(f"cache: {cache} ({where or 'not saved'})")
            if asset.build_info.get("cache_problem"):
                print(f"cache refused: {asset.build_info['cache_problem']}")
        if args.out is None:
            out = asset.build_info.get("cache_path")
    if args.out is not None or args.mesh is None:
        Path(out).absolute().parent.mkdir(parents=True, exist_ok=True)
        save_asset(asset, Path(out))
    seconds = time.perf_counter() - t0
    report = asset.report()
    print(report)  # the head line, the per-level table, repairs and the report's notes
    print(f"{how} in {seconds:.2f} s; " + (f"saved {out}" if out else "not saved (see the warning above)"))
    if args.json:
        write_text_atomic(Path(args.json), json.dumps({REPORT_KEY: 1, **report.to_dict()}, indent=2))
        print(f"report: {args.json}")
    return 0
