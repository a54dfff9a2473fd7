"""What every command of the command line shares: the scene it loads, the camera path it
plays, the streaming configuration its options make, and the budget check that needs the
scene. The options and their one validation are in `options`, the rules for the files the
commands write in `outputs`.

Each command module (`build`, `preview`, `replay`, `render`, `sweep`, `info`) imports from
these three and from `pictures`; none imports another command, and no module reads another's
private names (`tests/test_cli_modules.py` checks the import graph).
"""

from __future__ import annotations

import argparse
import math
import sys

__all__ = [
    "MIB",
    "DEMO_SCENE",
    "DEMO_GEOMETRY_MB",
    "SAMPLE_GEOMETRY_MB",
    "plural",
    "lod_config",
    "load_scene",
    "chosen_path",
    "scene_path",
    "approach_path",
    "backend",
    "geometry_mb",
    "streaming_config",
    "smallest_streamed_group",
    "check_budgets_bind",
    "progress",
]

MIB = 1 << 20

# The command line's default scene: the demo mesh on a 4 x 4 grid of unique geometries (each
# streams on its own, as in the sample's default scene), with a geometry budget that binds
# for the middle of its camera path (its peak need is about 36 MiB).
DEMO_SCENE = "the demo scene: 16 unique copies of a 100k-triangle bumpy torus"
DEMO_GEOMETRY_MB = 16.0
SAMPLE_GEOMETRY_MB = 2048.0


def plural(n: int, word: str, words: str | None = None) -> str:
    """'1 instance', '2 instances' (`words`: an irregular plural, 'geometries')."""
    return f"{n:,} {word if n == 1 else (words or word + 's')}"


def lod_config(args: argparse.Namespace):
    """The build options of the command line as a LodConfig (every command that builds)."""
    from ..lod import LodConfig

    return LodConfig(
        cluster_triangles=args.cluster_triangles,
        cluster_vertices=args.cluster_vertices,
        group_clusters=args.group_clusters,
        node_width=args.node_width,
        decimation=args.decimation,
        error_metric=args.error_metric,
    )


def load_scene(source: str | None, config=None, demo_unique: bool = False):
    """The demo scene (with `demo_unique`, 16 unique geometries: `DEMO_SCENE`, the default of
    replay, render and preview), a saved asset (.npz), or a mesh / scene file built with
    `config` (a LodConfig; its cache is keyed by it)."""
    from ..scene import Scene, demo_scene

    if source is None:
        return demo_scene(unique=demo_unique, config=config)
    if source.endswith(".npz"):
        from ..lod.assetio import load_asset

        return Scene.from_assets([load_asset(source)])
    from ..lod.config import LodConfig

    check_mesh_cache(source, LodConfig() if config is None else config)
    return Scene.from_file(source, config=config)


def check_mesh_cache(mesh, config) -> None:
    """A mesh's asset cache (next to it, or in the user's cache folder) is never a file that
    is not a jaxstream asset: building the mesh would replace it (a damaged asset is rebuilt
    and replaced). Checked before the build, by every command that reads a mesh."""
    from ..lod.assetio import cache_paths, is_asset_file

    for cache in cache_paths(mesh, None, config):
        if cache.exists() and not is_asset_file(cache):
            raise ValueError(f"{mesh}: its cache file {cache} exists and is not a jaxstream asset; it is never "
                             "overwritten (move it, or build the asset elsewhere: jaxstream build MESH --out FILE)")  # fmt: skip


def chosen_path(args: argparse.Namespace):
    """The path that --path and --path-index choose, read and checked before any long work
    (None without --path: the scene's own path, once the scene is loaded)."""
    import warnings

    from ..scene import CameraPath, CameraPathError, CameraPathWarning

    if args.path is None:
        if args.path_index is not None:
            raise ValueError("--path-index needs --path (the scene's own camera path is a single path)")
        return None
    index = 0 if args.path_index is None else args.path_index
    if index < 0:
        raise ValueError(f"--path-index must be >= 0, got {index}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CameraPathWarning)
        try:
            paths = CameraPath.load_all(args.path)
        except CameraPathError as error:
            raise ValueError(f"--path {error}") from error
    for w in caught:  # what the sample would skip without a word: one line each
        if issubclass(w.category, CameraPathWarning):
            print(f"jaxstream {args.command}: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if index >= len(paths):
        raise ValueError(
            f"--path-index {index} is out of range: {args.path} holds {len(paths)} camera path(s) "
            f"(indices 0 to {len(paths) - 1})"
        )
    path = paths[index]
    if path.empty:
        raise ValueError(
            f"--path-index {index}: that path of {args.path} has no keyframes (a header only), "
            "so there is nothing to play"
        )
    return path


def cameras(path, scene, args) -> list:
    """The frames' cameras of a path in a scene, as the view options say: the viewport of
    --width x --height; the fov of --fov, else of --view for the scene's own path (the
    keyframes' for a --path file); view "sample": the clip planes the path carries, else the
    ones the sample gives the scene (`Scene.clip_planes`); view "hd": near 0.01 (a --path
    file's own near) and no far plane."""
    import math

    from ..scene.camera import VIEWS

    near = far = None
    if args.view == "sample" and (path.near is None or path.far is None):
        near, far = scene.clip_planes()
        near, far = (path.near if path.near is not None else near), (path.far if path.far is not None else far)
    if args.view == "hd":  # jaxstream's earlier view: no clip planes from the scene (a --path file's near stays)
        near, far = (path.near if args.path is not None and path.near is not None else 0.01), math.inf
    cams = path.cameras(args.frames, height=args.height, width=args.width, near=near, far=far)
    fov = args.fov if args.fov is not None else (VIEWS[args.view]["fov_y_degrees"] if args.path is None else None)
    return cams if fov is None else [c.replace(fov_y_degrees=fov) for c in cams]


def scene_path(scene):
    """The scene's own camera path; for a scene of one instance, `approach_path` (an orbit
    that moves away, so that the pictures show several levels of detail); else a flythrough
    of its bounds."""
    from ..scene import demo_path

    if scene.default_path is not None:
        return scene.default_path
    if scene.num_instances == 1:
        return approach_path(*scene.bounds())
    return demo_path(scene)


def approach_path(bounds_min, bounds_max, turns: float = 1.25, near: float = 1.0, far: float = 6.0, rise: float = 0.2):
    """A single mesh's default camera path: one and a quarter turns around it, low over its
    middle, from `near` to `far` bounding radii away (the distance grows geometrically), so
    the mesh is seen close (its finest levels near the camera) and then ever coarser as it
    shrinks on screen; looking a little below its centre, so near and far parts differ."""
    import numpy as np

    from ..scene import CameraPath
    from ..scene.path import Keyframe

    lo, hi = np.asarray(bounds_min, np.float64), np.asarray(bounds_max, np.float64)
    c = (lo + hi) / 2.0
    r = float(np.linalg.norm(hi - lo)) / 2.0 or 1.0
    keys = []
    count = 11
    for k in range(count):
        t = k / (count - 1)
        a = 2.0 * np.pi * turns * t
        d = r * near * (far / near) ** t
        eye = c + np.array([d * np.cos(a), rise * d, d * np.sin(a)])
        keys.append(Keyframe(tuple(eye), tuple(c - np.array([0.0, 0.1 * r, 0.0]))))
    return CameraPath(tuple(keys), smooth=True, loop=False, duration=20.0)


def backend() -> str:
    """The JAX backend and its first device, as every summary names it."""
    import jax

    devices = jax.devices()
    return f"{jax.default_backend()} ({len(devices)} x {devices[0].device_kind})"


def geometry_mb(args: argparse.Namespace) -> float:
    """--geometry-mb, or its default: 16 MiB for the demo scene (it binds), else the sample's."""
    if args.geometry_mb is not None:
        return args.geometry_mb
    return DEMO_GEOMETRY_MB if args.scene is None else SAMPLE_GEOMETRY_MB


def streaming_config(args: argparse.Namespace, **numbers):
    """The streaming options as a StreamingConfig; `numbers` (geometry_mb, transfer_mb,
    max_loads, age_threshold) replace the options' own values (sweep passes the largest of
    each of its lists)."""
    from ..config import StreamingConfig
    from ..runtime import RuntimeConfig

    n = dict(transfer_mb=args.transfer_mb, max_loads=args.max_loads, age_threshold=args.age_threshold)
    n.update(numbers)
    return StreamingConfig(
        geometry_bytes=int((n["geometry_mb"] if "geometry_mb" in n else geometry_mb(args)) * MIB),
        transfer_bytes_per_frame=int(n["transfer_mb"] * MIB),
        max_loads=n["max_loads"],
        age_threshold=n["age_threshold"],
        latency_frames=args.latency,
        async_transfer=args.async_transfer,
        adaptive_error=args.adaptive_error,
        task_model=args.task_model,
        request_order=args.request_order,
        culling=args.culling,
        culling_bounds=args.culling_bounds,
        occlusion=args.occlusion,
        occlusion_viewport=(args.width, args.height),
        two_pass=args.two_pass,
        runtime=RuntimeConfig(),
        ray_tracing=args.ray_tracing is not None,
        clas_scheme=args.ray_tracing or "allocator",
        clas_max_bytes=int(args.clas_mb * MIB),
    )


def smallest_streamed_group(scene, config) -> int:
    """Bytes of the smallest group that streams (not persistent), 0 if none streams."""
    import numpy as np

    from ..runtime.streaming import UNIT_BYTES, scene_tables

    t = scene_tables(scene, to_device=False, config=config)
    units = np.asarray(t.group_units)[~np.asarray(t.group_persistent)]
    return int(units.min()) * UNIT_BYTES if units.size else 0


def _smallest_mb(nbytes: int) -> str:
    """The smallest MiB figure (6 decimals) whose bytes (as the options round them) hold `nbytes`."""
    mb = math.ceil(nbytes / MIB * 1e6) / 1e6
    while int(mb * MIB) < nbytes:
        mb += 1e-6
    return f"{mb:.6f}".rstrip("0").rstrip(".")


def check_budgets_bind(scene, config, geometry_mb: list[float], transfer_mb: list[float]) -> None:
    """A geometry or transfer budget below every streamed group lets no load happen (any
    streamed group may be the first requested, whatever its level): refused once the scene
    is loaded, before anything compiles, naming the smallest value that lets one load. At
    that value a load happens once the smallest group is the first request of a frame that
    fits (loads are served in request order, up to the first that does not fit)."""
    smallest = smallest_streamed_group(scene, config)
    if not smallest:
        return
    for option, values in (("--geometry-mb", geometry_mb), ("--transfer-mb", transfer_mb)):
        low = [v for v in values if int(v * MIB) < smallest]
        if low:
            raise ValueError(
                f"{option} {low[0]:g} is below every streamed group of the scene (the smallest is "
                f"{smallest / 1024:.1f} KiB), so no load could happen: give at least {_smallest_mb(smallest)}"
            )


def progress(total: int, quiet: bool, desc: str, unit: str = "frame"):
    """A tqdm bar, or None when quiet."""
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc)
