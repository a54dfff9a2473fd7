"""The command line's options, shared by every command that has them, and their one
validation: `validate(args)` checks every option `args` has by the same rule and with the
same one-line message, naming the option once, whatever the command, before any work.
Budgets that need the scene (a budget below every streamed group) are checked by
`common.check_budgets_bind` once the scene is loaded, before anything compiles."""

from __future__ import annotations

import argparse
import math

from .common import DEMO_GEOMETRY_MB, SAMPLE_GEOMETRY_MB

__all__ = [
    "Help",
    "check_number",
    "check_int",
    "path_options",
    "camera_options",
    "streaming_options",
    "build_options",
    "ray_options",
    "force_option",
    "validate",
]


class Help(argparse.ArgumentDefaultsHelpFormatter):
    """Help with each option's default, except where there is none to show."""

    def _get_help_string(self, action):
        if action.default is None or isinstance(action.default, bool) or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def check_number(option: str, value, low: float = 0.0, low_open: bool = False, high: float | None = None) -> None:
    """A finite number >= low (> low when `low_open`), <= high when given."""
    ok = isinstance(value, (int, float)) and math.isfinite(value) and (value > low if low_open else value >= low)
    if ok and high is not None:
        ok = value <= high
    if not ok:
        bound = f"> {low:g}" if low_open else f">= {low:g}"
        top = f" and <= {high:g}" if high is not None else ""
        raise ValueError(f"{option} must be a finite number {bound}{top}, got {value!r}")


def check_int(option: str, value, low: int = 1, high: int | None = None) -> None:
    if value < low or (high is not None and value > high):
        top = f" and <= {high}" if high is not None else ""
        raise ValueError(f"{option} must be an integer >= {low}{top}, got {value}")


def path_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--path", help="camera path file in the sample's format (default: the scene's own path)")
    p.add_argument(
        "--path-index",
        type=int,
        metavar="N",
        help="which path of the --path file to play, counting from 0, as the sample's --runcamerapath "
        "index (a file holds one path per 'smooth' header; default 0)",
    )


def camera_options(p: argparse.ArgumentParser, frames: int, lists: bool = False) -> None:
    """--frames, --pixel-error (with `lists`, comma separated targets) and the view options."""
    p.add_argument("--frames", type=int, default=frames, metavar="N", help="frames sampled along the camera path")
    if lists:
        p.add_argument("--pixel-error", default="0.25,0.5,1,2,4,8", metavar="PX,...",
                       help="LoD targets: the largest projected error to draw, in pixels, comma separated")  # fmt: skip
    else:
        p.add_argument("--pixel-error", type=float, default=1.0, metavar="PX",
                       help="LoD target: the largest projected error to draw, in pixels")  # fmt: skip
    view_options(p)


def view_options(p: argparse.ArgumentParser) -> None:
    """--view, --height, --width, --fov (filled and checked by `validate`, used by
    `common.cameras`)."""
    from ..scene.camera import DEFAULT_VIEW, VIEWS

    sample, hd = VIEWS["sample"], VIEWS["hd"]
    p.add_argument("--view", choices=tuple(VIEWS), default=DEFAULT_VIEW,
                   help=f"the viewport and fov a pixel is measured in: the sample's (fov {sample['fov_y_degrees']:g}, its "
                   f"pane of {sample['width']} x {sample['height']}, its clip planes from the scene's size; default) or "
                   f"jaxstream's earlier one (fov {hd['fov_y_degrees']:g}, {hd['width']} x {hd['height']}, near 0.01, no "
                   "far plane)")  # fmt: skip
    p.add_argument("--height", type=int, default=None, metavar="PX",
                   help=f"viewport height the LoD is chosen for, pixels (default: the view's, {sample['height']} or "
                   f"{hd['height']})")  # fmt: skip
    p.add_argument("--width", type=int, default=None, metavar="PX",
                   help=f"viewport width, pixels (default: the view's, {sample['width']} or {hd['width']})")  # fmt: skip
    p.add_argument("--fov", type=float, default=None, metavar="DEG",
                   help="vertical field of view of every frame, degrees (default: the view's for the scene's own path; "
                   "a --path file's keyframes)")  # fmt: skip


def streaming_options(p: argparse.ArgumentParser, lists: bool = False) -> None:
    """The streaming options; with `lists` (sweep) the budgets take comma-separated lists."""
    g = p.add_argument_group("streaming" + (" (budgets: comma-separated lists; every combination is a setting)"
                                            if lists else ""))  # fmt: skip
    many = ", comma separated" if lists else ""
    number = str if lists else float
    whole = str if lists else int
    g.add_argument("--geometry-mb", type=number, default=None, metavar="MIB",
                   help=f"geometry memory budget for streamed groups, MiB{many} (default {SAMPLE_GEOMETRY_MB:g}, the "
                   f"sample's; for the demo scene {DEMO_GEOMETRY_MB:g}" + (f",{SAMPLE_GEOMETRY_MB:g}" if lists else "")
                   + ", so that it binds)")  # fmt: skip
    g.add_argument("--transfer-mb", type=number, default="32" if lists else 32.0, metavar="MIB",
                   help=f"upload budget per frame, MiB{many}")  # fmt: skip
    g.add_argument("--max-loads", type=whole, default="128" if lists else 128, metavar="N",
                   help=f"most group loads served per frame{many}" + ("; the largest sets the load list's capacity"
                                                                    if lists else ""))  # fmt: skip
    g.add_argument("--age-threshold", type=whole, default="16" if lists else 16, metavar="FRAMES",
                   help=f"a resident group unused for this many frames is unloaded{many}")  # fmt: skip
    g.add_argument("--latency", type=int, default=2, metavar="FRAMES",
                   help="frames between a frame's requests and the host reading them")  # fmt: skip
    g.add_argument("--async-transfer", action="store_true",
                   help="uploads wait for a transfer queue's bandwidth (default: they land in their frame)")  # fmt: skip
    g.add_argument("--task-model", choices=("slots", "queue"), default="slots",
                   help="update tasks: the sample's 3 slots per kind and its stalls, or a FIFO of 3")  # fmt: skip
    g.add_argument("--request-order", choices=("chunks", "bfs"), default="chunks",
                   help="load list order: the sample's warp chunks (modelled), or traversal order")  # fmt: skip
    g.add_argument("--adaptive-error", action="store_true",
                   help="raise the pixel error under memory pressure, as the sample's adaptive option")  # fmt: skip
    g.add_argument("--culling", action="store_true",
                   help="frustum culling: what is out of view is not traversed, requested or drawn")  # fmt: skip
    g.add_argument("--culling-bounds", choices=("boxes", "spheres"), default="boxes",
                   help="what --culling tests: boxes by their 8 projected corners (the sample's; default) or "
                   "bounding spheres against the frustum's planes")  # fmt: skip
    g.add_argument("--occlusion", action="store_true",
                   help="with --culling (boxes, raster): also the sample's HiZ occlusion culling, each frame's depth "
                   "hiding what lies behind it from the next frame (off by default: it draws a depth image and its "
                   "pyramid every frame; the sample has it on)")  # fmt: skip
    g.add_argument("--two-pass", action="store_true",
                   help="with --occlusion: the sample's two-pass culling, a second pass re-testing what the first "
                   "culled with this frame's view against the first pass's depth (off by default, as the sample's)")  # fmt: skip
    g.add_argument("--ray-tracing", choices=("allocator", "compaction"),
                   help="also simulate the CLAS memory of ray tracing with this scheme (default: raster only)")  # fmt: skip
    g.add_argument("--clas-mb", type=float, default=2048.0, metavar="MIB",
                   help="CLAS memory budget with --ray-tracing, MiB (a multiple of 4, at least 128)")  # fmt: skip


def build_options(p: argparse.ArgumentParser, rebuild: bool = True) -> None:
    """The LoD build options, on every command that builds a mesh (the cache is keyed by them)."""
    g = p.add_argument_group("LoD build (for a mesh file or the demo; each set of options has its own cache file)")
    g.add_argument("--cluster-triangles", type=int, default=128, metavar="N", help="most triangles in one cluster")
    g.add_argument("--cluster-vertices", type=int, default=128, metavar="N", help="most unique vertices in one cluster")
    g.add_argument("--group-clusters", type=int, default=32, metavar="N",
                   help="most clusters in one group (the unit that streams)")  # fmt: skip
    g.add_argument("--node-width", type=int, default=8, metavar="N", help="most children of a hierarchy node")
    g.add_argument("--decimation", type=float, default=0.5, metavar="F",
                   help="each group is simplified to about this fraction of its triangles")  # fmt: skip
    g.add_argument("--error-metric", choices=("sample", "bound"), default="sample",
                   help="group errors: the sample's quadric estimate, or a conservative deviation bound")  # fmt: skip
    if rebuild:
        g.add_argument("--rebuild", action="store_true", help="build again, ignoring a cached build of the mesh file")


def ray_options(p: argparse.ArgumentParser, sweep: bool) -> None:
    """--ray [ADDRESS] and its task options (jaxstream.distributed; the `ray` extra)."""
    g = p.add_argument_group("on a Ray cluster (pip install 'jaxstream[ray]'; docs/ray.md)")
    g.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on Ray: join the cluster at ADDRESS ('auto', 'ray://head:10001'), or without one "
                   "start a local Ray instance" + ("; each task sweeps a batch of settings on its worker's devices"
                                                   if sweep else "; one task per mesh file"))  # fmt: skip
    g.add_argument("--ray-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray instance --ray starts (default: all)")  # fmt: skip
    g.add_argument("--max-retries", type=int, default=3, metavar="N", help="times a task whose worker died is run again")
    if sweep:
        g.add_argument("--ray-batch", type=int, default=None, metavar="N",
                       help="settings per task (default: about two batches per task slot of the cluster)")  # fmt: skip
        g.add_argument("--gpus-per-task", type=float, default=None, metavar="G",
                       help="GPUs a task asks for (default: a whole GPU node's where the cluster has GPUs, else 0)")  # fmt: skip
        g.add_argument("--resume", metavar="DIR",
                       help="with --ray: keep finished batches in DIR, and skip the settings already there")  # fmt: skip


def force_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace {what} that exists (never a file jaxstream did not write, nor an input)")  # fmt: skip


def _number_list(option: str, text, kind=float) -> list:
    """A comma-separated list option as numbers (each checked by `validate`), none repeated."""
    if isinstance(text, (int, float)):
        return [text]
    values = []
    for part in (p.strip() for p in str(text).split(",")):
        try:
            values.append(kind(part))
        except ValueError:
            what = "a number" if kind is float else "an integer"
            raise ValueError(f"{option}: {part!r} is not {what}") from None
    if len(set(values)) != len(values):
        raise ValueError(f"{option}: {text!r} repeats a value")
    return values


# option -> (attribute, kind, low, low_open, high)
_NUMBERS = {
    "--pixel-error": ("pixel_error", float, 0.0, True, None),
    "--geometry-mb": ("geometry_mb", float, 0.0, True, 32 * 1024 - 1),
    "--transfer-mb": ("transfer_mb", float, 0.0, True, 32 * 1024 - 1),
    "--clas-mb": ("clas_mb", float, 0.0, False, 32 * 1024 - 1),
    "--max-loads": ("max_loads", int, 1, False, None),
    "--age-threshold": ("age_threshold", int, 0, False, 65534),
    "--frames": ("frames", int, 1, False, None),
    "--latency": ("latency", int, 1, False, None),
    "--height": ("height", int, 1, False, None),
    "--width": ("width", int, 1, False, None),
    "--triangles": ("triangles", int, 1, False, None),
    "--repeat": ("repeat", int, 1, False, None),
    "--frame": ("frame", int, 0, False, None),
    "--ray-cpus": ("ray_cpus", int, 1, False, None),
    "--ray-batch": ("ray_batch", int, 1, False, None),
    "--gpus-per-task": ("gpus_per_task", float, 0.0, False, None),
    "--max-retries": ("max_retries", int, 0, False, None),
}


_LISTS = {"pixel_error", "geometry_mb", "transfer_mb", "max_loads", "age_threshold"}


def validate(args: argparse.Namespace, lists: bool = False) -> None:
    """Every option `args` has, checked by the same rule whatever the command, before any
    work: one ValueError naming the option once. With `lists` (sweep), the budget and
    pixel-error options are comma-separated lists, turned into lists of numbers here."""
    if getattr(args, "view", None) is not None:  # --height and --width default to the view's
        from ..scene.camera import VIEWS

        view = VIEWS[args.view]
        args.height = view["height"] if args.height is None else args.height
        args.width = view["width"] if args.width is None else args.width
        if args.fov is not None and not 0.0 < args.fov < 180.0:
            raise ValueError(f"--fov must lie in (0, 180) degrees, got {args.fov!r}")
    for option, (name, kind, low, low_open, high) in _NUMBERS.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        if lists and name in _LISTS:
            values = _number_list(option, value, kind)
            setattr(args, name, values)
        else:
            values = [value]
        for v in values:
            if kind is float:
                check_number(option, v, low, low_open, high)
            else:
                check_int(option, v, low, high)
    if getattr(args, "ray_tracing", None) and not (args.clas_mb >= 128 and args.clas_mb % 4 == 0):
        raise ValueError(
            f"--clas-mb must be a multiple of 4 (one allocator sector, MiB) and at least 128 (the CLAS "
            f"buffer's first size), got {args.clas_mb:g}"
        )
    if getattr(args, "occlusion", False):
        if not args.culling or args.culling_bounds != "boxes" or getattr(args, "ray_tracing", None):
            raise ValueError("--occlusion needs --culling with --culling-bounds boxes and no --ray-tracing (the "
                             "sample's occlusion test is part of raster box culling)")  # fmt: skip
    if getattr(args, "two_pass", False) and not getattr(args, "occlusion", False):
        raise ValueError("--two-pass needs --occlusion (its second pass re-tests against the first pass's depth)")
    if getattr(args, "task_model", None) == "slots" and not 1 <= args.latency <= 3:
        raise ValueError(f"--latency {args.latency}: --task-model slots (the sample's 3 request slots) takes 1 to 3 "
                         "frames; --task-model queue takes any latency")  # fmt: skip
    if getattr(args, "ray", None) is None:
        for option, name in (("--ray-cpus", "ray_cpus"), ("--ray-batch", "ray_batch"), ("--gpus-per-task", "gpus_per_task"),
                             ("--resume", "resume")):  # fmt: skip
            if getattr(args, name, None) is not None:
                raise ValueError(f"{option} needs --ray (it sets how the work runs on a Ray cluster)")
    if getattr(args, "frame", None) is not None and not args.frame < args.frames:
        raise ValueError(f"--frame {args.frame} is not a frame of the replay: it has --frames {args.frames} "
                         f"(0 to {args.frames - 1})")  # fmt: skip
