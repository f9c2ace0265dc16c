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


def render_episode(env, policy, scenario) -> tuple[list[np.ndarray], float]:
    """Frames (every FRAME_EVERY_STEPS steps) of one episode and its final error [m]; ``env``
    must have render_mode="rgb_array"."""
    obs, _ = env.reset(options={"scenario": scenario})
    frames = [env.render()]
    error = float("nan")
    for t in range(env.config.episode_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        error = info["error_m"]
        if t % FRAME_EVERY_STEPS == FRAME_EVERY_STEPS - 1:
            frames.append(env.render())
        if terminated or truncated:
            break
    return frames, error
