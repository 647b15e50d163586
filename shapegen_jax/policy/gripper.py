"""The gripper driver between a policy's predicted widths and the world's gripper, and the
same rule applied to recorded widths, so that a policy trains on the widths it will see.

The world's gripper closes on any narrowing command and lets go on any widening one
(world/replay.py: a Robotiq closing on its force limit), while a learnt width creeps:
it starts narrowing a few frames before the arm has arrived, and wanders by a millimetre
or two while it holds (measured: README, "Policies"). So the executed width changes only
when the command is past a threshold, as a gripper driver's command filter does: it
narrows once the command is more than `band` (m) below the executed width and below
half-way between it and the narrowest width commanded next (so a closing is one motion,
late in the ramp), and widens once the command is more than `band` above it.

The state a rollout feeds back is the executed width (evaluation/closed_loop.py), which
is not the recorded one: the fingers stay open at rest above the grasp until the ramp
is half-way, a state the demos hold for one frame. `driven_episode_widths` replays the
rule on recorded widths, for training on what the driver will execute (PolicyFitConfig
.width_driver_band; measured: README, "Sampling, local points, and training on the
driven widths").
"""

from __future__ import annotations

import numpy as np


def driver_step(command: np.ndarray, held: np.ndarray, narrowest: np.ndarray,
                band: float) -> np.ndarray:
    """One step of the rule (module docstring): commands, executed widths and narrowest
    widths to come, all [B] -> the executed widths [B]."""
    narrows = (command < held - band) & (command < 0.5 * (held + narrowest))
    widens = command > held + band
    return np.where(narrows | widens, command, held)


def driven_widths(commands: np.ndarray, last: np.ndarray, narrowest: np.ndarray,
                  band: float) -> np.ndarray:
    """The widths the driver executes for predicted chunks' commands [B, K], from the
    widths executed last [B], given the narrowest width of each predicted chunk [B].
    band 0: the commands themselves."""
    if band <= 0:
        return np.asarray(commands, np.float64)
    out = np.empty(np.shape(commands), np.float64)
    held = np.asarray(last, np.float64).copy()
    for k in range(out.shape[1]):  # K = n_action_steps (8): a loop over chunk steps
        held = driver_step(commands[:, k], held, narrowest, band)
        out[:, k] = held
    return out


def driven_episode_widths(widths: np.ndarray, episode_ends: np.ndarray, band: float,
                          lookahead: int) -> np.ndarray:
    """The widths the driver would execute if each episode's recorded widths [T] were its
    commands, frame by frame, the narrowest width to come being the least of the next
    `lookahead` commands (a chunk's), from each episode's first width -> [T] float64.
    band 0: the widths themselves."""
    widths = np.asarray(widths, np.float64)
    if band <= 0:
        return widths.copy()
    starts = np.concatenate([[0], episode_ends[:-1]]).astype(np.int64)
    lengths = np.asarray(episode_ends, np.int64) - starts
    longest = int(lengths.max())
    # Episodes as rows, padded with +inf (never the narrowest, never past a band below).
    frame = np.arange(longest + lookahead)[None, :]
    valid = frame < lengths[:, None]
    padded = np.where(valid, widths[np.minimum(starts[:, None] + frame, len(widths) - 1)],
                      np.inf)
    narrowest = np.lib.stride_tricks.sliding_window_view(padded, lookahead, axis=1)[
        :, :longest].min(-1)                                                # [E, longest]
    held = padded[:, 0].copy()
    out = np.empty((len(lengths), longest))
    for t in range(longest):  # a loop over frames of the longest episode, at load time
        held = np.where(valid[:, t], driver_step(padded[:, t], held, narrowest[:, t], band),
                        held)
        out[:, t] = held
    return out[valid[:, :longest]]
