"""Save one PNG per scenario (README pictures): ``python -m sim_bridge.render_all OUT_DIR [--steps N]``.

Each picture shows the scene after ``steps`` env steps of the heterogeneous reference policies (seeded).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .env import SCENARIOS, make_env
from .policies import reference_policies


def render_all(out_dir: str | Path, steps: int = 40, seed: int = 3, size: int = 400) -> list[Path]:
    """Write <out_dir>/<scenario>.png for every scenario; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in SCENARIOS:
        env = make_env(name, render_mode="rgb_array", render_size=size)
        pols = reference_policies(name, "heterogeneous")
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            if not env.agents:
                break
            with torch.no_grad():
                acts = {
                    a: pols[i](torch.as_tensor(obs[a][None]))[0][0].numpy()
                    for i, a in enumerate(env.possible_agents)
                }
            obs, *_ = env.step(acts)
        img = env.render()
        path = out / f"{name}.png"
        Image.fromarray(np.asarray(img)).save(path)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    """Command line: render every scenario's frames into ``out_dir``; prints the written paths."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out_dir")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    for p in render_all(args.out_dir, steps=args.steps, seed=args.seed):
        print(p)


if __name__ == "__main__":
    main()
