"""What a rendered frame costs, against the physics and against MuJoCo's default shadow map.

Prints, in one run on the scene the env renders (640x480, ``MUJOCO_GL`` as set, EGL by
default): seconds per frame at the scene's shadow map (``visual/quality/shadowsize``, 1024) and
at MuJoCo's default 4096, their ratio, and frames per second of a whole rendered episode
(``evaluation/video.py``: a frame every 8 physics steps). Without a GPU, EGL renders in software
and the shadow map is most of a frame's cost. Usage:

    python benchmarks/render_speed.py [--frames 20] [--nodes E]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from avmc.envs.reach import ReachEnv  # noqa: E402
from avmc.evaluation.video import render_episode  # noqa: E402
from avmc.robot.scenario import sample_scenarios  # noqa: E402


def seconds_per_frame(model: mujoco.MjModel, data: mujoco.MjData, frames: int) -> float:
    renderer = mujoco.Renderer(model, 480, 640)
    try:
        renderer.update_scene(data)
        renderer.render()  # the first frame sets up the context and uploads the textures
        start = time.perf_counter()
        for _ in range(frames):
            renderer.update_scene(data)
            renderer.render()
        return (time.perf_counter() - start) / frames
    finally:
        renderer.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--nodes", default="E")
    args = parser.parse_args()
    env = ReachEnv(render_mode="rgb_array", configuration=args.nodes)
    env.reset(seed=0)
    model, data = env.scene.model, env.scene.data
    ours = model.vis.quality.shadowsize
    scene_s = seconds_per_frame(model, data, args.frames)
    model.vis.quality.shadowsize = 4096
    default_s = seconds_per_frame(model, data, args.frames)
    model.vis.quality.shadowsize = ours
    print(f"MUJOCO_GL={os.environ['MUJOCO_GL']}, 640x480")
    print(f"shadow map {ours}: {scene_s * 1e3:.1f} ms/frame")
    print(f"shadow map 4096 (MuJoCo's default): {default_s * 1e3:.1f} ms/frame")
    print(f"ratio: {default_s / scene_s:.2f}x")
    scenario = sample_scenarios(1, 0, "eval", env.distribution)[0]
    start = time.perf_counter()
    frames, _ = render_episode(env, lambda obs: env.action_space.sample() * 0, scenario)
    wall = time.perf_counter() - start
    print(f"one rendered episode (zero action): {len(frames)} frames in {wall:.1f} s, "
          f"{len(frames) / wall:.1f} frames/s")
    env.close()


if __name__ == "__main__":
    main()
