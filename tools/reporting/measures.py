"""What the tooling measures rather than reads from records: the mean return of uniform random actions
(the 0 of normalised scores), a saved agent's act check, and a filmstrip of a video's frames."""

import numpy as np

from .runs import ReportError


def random_return(env_id, episodes, seed):
    """Mean episode return of uniform random actions: the 0 of the normalised scores."""
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def act_check(agent, env_id, seed=12345):
    """An agent's act_check: 16 states of its own un-noised episode from reset(seed) (every 8th of its first
    128 steps) and act() on them, so that a copy of the agent can be checked on any machine."""
    import gymnasium as gym

    env, states = gym.make(env_id), []
    obs = env.reset(seed=seed)[0]
    for _ in range(128):
        states.append(obs)
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        obs = env.reset()[0] if terminated or truncated else obs
    states = np.array(states[::8], np.float32)
    return {
        "states": states.tolist(),
        "actions": agent.act(states).astype(float).tolist(),
        "how": "report.py act-check: every 8th state of the agent's un-noised episode from "
        f"reset(seed={seed}), first 128 steps; actions: agent.act(states)",
    }


def filmstrip(video, out, frames=6, height=160):
    """A PNG at out of a few frames of an mp4 (--capture-video's), evenly spaced from first to last, side by
    side, each height pixels high."""
    import imageio.v2 as imageio
    from PIL import Image

    try:
        images = imageio.mimread(video, memtest=False)
    except (OSError, ValueError, RuntimeError) as e:
        raise ReportError(f"cannot read the video {video!r} ({type(e).__name__}: {e})") from None
    picks = np.linspace(0, len(images) - 1, min(frames, len(images))).round().astype(int)
    tiles = [Image.fromarray(images[i]) for i in picks]
    width = round(tiles[0].width * height / tiles[0].height)
    strip = Image.new("RGB", (len(tiles) * (width + 4) - 4, height), "white")
    for k, tile in enumerate(tiles):
        strip.paste(tile.resize((width, height), Image.LANCZOS), (k * (width + 4), 0))
    strip.save(out, optimize=True)
