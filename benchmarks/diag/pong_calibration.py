"""Fit and check the RAM -> screen map of :class:`torchrl_swb.external.PongObjects` on Pong frames.

Plays random actions in ``ALE/Pong-v5`` (frameskip 1, no sticky actions), finds the ball (colour
236, 236, 236) and the two paddles (92, 186, 92 right; 213, 130, 74 left) in the playfield rows
34-193, fits screen = a * byte + b by least squares per object, and prints the fit, the reader's
own constants and their median / 95th-percentile error in screen pixels, and how often the ball
is drawn while its y byte is 0 (the reader calls it absent then).

    python benchmarks/diag/pong_calibration.py --steps 3000
"""
import argparse

import gymnasium as gym
import numpy as np

from torchrl_swb.external import PongObjects

COLOURS = {"ball": (236, 236, 236), "player": (92, 186, 92), "opponent": (213, 130, 74)}
BYTES = {"ball_x": 49, "ball_y": 54, "player": 51, "opponent": 50}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    import ale_py

    gym.register_envs(ale_py)
    env = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0)
    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    samples = {k: ([], []) for k in ("ball_x", "ball_y", "player", "opponent")}
    drawn_while_absent = absent = 0
    try:
        for _ in range(args.steps):
            obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            ram = env.unwrapped.ale.getRAM()
            play = obs[34:194]
            where = {k: np.argwhere((play == c).all(-1)) for k, c in COLOURS.items()}
            if ram[54] == 0:
                absent += 1
                drawn_while_absent += len(where["ball"]) > 0
            elif len(where["ball"]):
                r, c = where["ball"].mean(0)
                samples["ball_x"][0].append(ram[49]), samples["ball_x"][1].append(c)
                samples["ball_y"][0].append(ram[54]), samples["ball_y"][1].append(r + 34)
            for k in ("player", "opponent"):
                if len(where[k]):
                    samples[k][0].append(ram[BYTES[k]]), samples[k][1].append(where[k][:, 0].mean() + 34)
            if term or trunc:
                obs, _ = env.reset()
    finally:
        env.close()
    ours = {"ball_x": PongObjects.BALL_X, "ball_y": PongObjects.BALL_Y, "player": PongObjects.PLAYER_Y,
            "opponent": PongObjects.OPPONENT_Y}
    for k, (b, s) in samples.items():
        b, s = np.asarray(b, float), np.asarray(s, float)
        A = np.stack([b, np.ones_like(b)], 1)
        fit = np.linalg.lstsq(A, s, rcond=None)[0]
        err = np.abs(A @ np.asarray(ours[k]) - s)
        print(f"{k:9s} n={len(b):5d}  fit a={fit[0]:.3f} b={fit[1]:.2f}  reader a={ours[k][0]} b={ours[k][1]}: "
              f"error median {np.median(err):.2f} px, 95th percentile {np.percentile(err, 95):.2f} px")
    print(f"ball drawn on {drawn_while_absent} of the {absent} frames with its y byte 0")


if __name__ == "__main__":
    main()
