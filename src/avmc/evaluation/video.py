"""Writing rendered episodes to video (MuJoCo offscreen; MUJOCO_GL=egl on a headless machine).

Needs the ``video`` extra (imageio with ffmpeg): ``pip install 'avmc[video]'``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError, needs_extra
from avmc.evaluation.episode import Policy, run_episode
from avmc.robot.scenario import Scenario, sample_scenarios

__all__ = ["FRAME_EVERY_STEPS", "VIDEO_SUFFIXES", "render_episode", "render_held_out",
           "write_video"]

FRAME_EVERY_STEPS = 8  # 240 Hz physics -> 30 frames per second
VIDEO_FPS = 30
VIDEO_SUFFIXES = (".mp4", ".gif", ".png")


def render_episode(env: ReachEnv, policy: Policy, scenario: Scenario
                   ) -> tuple[list[np.ndarray], float]:
    """Frames (after the reset, then every FRAME_EVERY_STEPS steps) of one episode and its
    final error [m]; ``env`` must have render_mode="rgb_array"."""
    trace = run_episode(env, policy, scenario, frame_every=FRAME_EVERY_STEPS)
    return trace.frames, float(trace.error_m[-1])


def render_held_out(factory, env: EnvConfig, seed: int, out: Path) -> tuple[Path, int, float]:
    """Render the first held-out episode (eval stream of ``seed``) of the policy ``factory``
    makes for the env into ``out``; (the file, frames, final error [m])."""
    reach = ReachEnv(render_mode="rgb_array", config=env)
    try:
        scenario = sample_scenarios(1, seed, "eval", reach.distribution)[0]
        if Path(out).suffix == ".png":  # the last frame only: rendered once, at the end
            error = float(run_episode(reach, factory(reach), scenario).error_m[-1])
            frames = [reach.render()]
        else:
            frames, error = render_episode(reach, factory(reach), scenario)
    finally:
        reach.close()
    return write_video(frames, out), len(frames), error


def write_video(frames: list[np.ndarray], path: Path, fps: int = VIDEO_FPS) -> Path:
    """Write frames as MP4 (ffmpeg) or GIF, or the last frame as PNG, by the file suffix."""
    try:
        import imageio.v2 as imageio
    except ImportError as err:  # pragma: no cover - an install without the extra
        raise needs_extra(err) from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    elif path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps, macro_block_size=8)
    elif path.suffix == ".png":
        imageio.imwrite(path, frames[-1])
    else:
        raise InputError(f"unknown video format {path.suffix!r}; allowed: .mp4, .gif, .png")
    return path
