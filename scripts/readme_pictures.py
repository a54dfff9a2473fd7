"""Regenerate the README's pictures (docs/images/) from the command line's default run.

    python scripts/readme_pictures.py

Streams the default scene of `jaxstream replay` (16 unique copies of the demo torus, 16 MiB of
geometry, 240 frames) frame by frame, exactly as the command line does, and writes:

- docs/images/frame_lod.png        frame --frame (default 120) coloured by LoD level
- docs/images/frame_residency.png  the same frame coloured by residency (forced stand-ins red)
- docs/images/memory.png           geometry memory over the frames against the budget

Needs the plots extra (matplotlib, Pillow).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxstream import cli  # noqa: E402
from jaxstream.host.streamer import Streamer  # noqa: E402
from jaxstream.plots import plot_run  # noqa: E402
from jaxstream.render import save_png  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frame", type=int, default=120, help="the frame to draw (default 120)")
    p.add_argument("--out", default=str(ROOT / "docs" / "images"), help="folder (default docs/images)")
    a = p.parse_args()
    # The command line's defaults, read from its own parser (so the pictures follow them).
    args = cli._parser().parse_args(["replay", "--quiet"])
    scene = cli._load_scene(None, cli._lod_config(args), demo_unique=True)
    cams = cli._scene_path(scene).cameras(args.frames, height=args.height, width=args.width)
    config = cli._streaming_config(args)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    st = Streamer(scene, config)
    size = dict(width=args.width // 2, height=args.height // 2)
    for f, cam in enumerate(cams):
        st.step(cam, args.pixel_error)
        if f == a.frame:
            for mode in ("lod", "residency"):
                path = save_png(out / f"frame_{mode}.png", st.render(mode, **size))
                print("wrote", path, f"({path.stat().st_size / 1024:.0f} KiB)")
    tmp = out / "_plots"
    plots = plot_run(st.history, tmp, transfer_budget_bytes=config.transfer_bytes_per_frame)
    memory = next(p for p in plots if p.name == "memory.png")
    target = out / "memory.png"
    memory.replace(target)
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    print("wrote", target, f"({target.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
