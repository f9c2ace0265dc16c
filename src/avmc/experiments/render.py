"""Writing rendered episodes to video (MuJoCo offscreen; MUJOCO_GL=egl on a headless machine)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

FRAME_EVERY_STEPS = 8  # 240 Hz physics -> 30 frames per second


def write_video(frames: list[np.ndarray], path: Path, fps: int = 30) -> Path:
    """Write frames as MP4 (ffmpeg) or GIF, chosen by the file suffix."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    elif path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps, macro_block_size=8)
    elif path.suffix == ".png":
        imageio.imwrite(path, frames[-1])
    else:
        raise ValueError(f"unknown video format {path.suffix!r}; allowed: .mp4, .gif, .png")
    return path
