"""A policy overfit on one demo reproduces it closed loop: the issue's end-to-end check
that training, the observation path and the rollout agree, on the path users take
(a recorded demo, its zarr, a trained population of one, a closed-loop rollout).

Its own file, so that pytest's loadfile workers run it beside test_policy.py."""

import dataclasses

import jax
import numpy as np

from shapegen_jax.demo import load_demo
from shapegen_jax.evaluation.closed_loop import PolicyController, rollout_cases
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.source import write_source_zarr
from shapegen_jax.policy.dataset import ObservationConfig, load_episodes
from shapegen_jax.policy.population import Member, train_population
from shapegen_jax.runs import make_demo
from shapegen_jax.runs.policy_setup import TABLE_FIT
from shapegen_jax.runs.workspace import Workspace
from shapegen_jax.world.recording import DEFAULT_SEEDS
from shapegen_jax.world.replay import replay_demo, shape_of
from shapegen_jax.world.rollout import run_rollouts


def test_policy_overfit_on_one_demo_reproduces_it_closed_loop(tmp_path):
    """hang_mug_0 at full length (199 frames) at a quarter of the resolution; the
    tables' network predicting the clean chunk (model.prediction "sample") in absolute
    rows, 3000 steps. Run closed loop at the demo's layout on the demo's mug, it follows
    the demo's path, closely on the approach (up to the expert's grasp) and within a few
    millimetres over the whole run.

    The task's verdict is printed, not asserted: whether the grasp and the hang clear
    the 2 mm tolerances turns on float-level differences between CPUs. Measured: seeds
    0, 1 and 2 all succeeded on the machine where this setting was chosen; on an AMD
    EPYC machine (stop 38) 1 of 4 seeds, 2 of 4 at 6000 steps, the policy closing at
    frames 49-113 against the demo's 53, while the path held (median gap 2.1-3.8 mm on
    the approach, at most 8.2 mm; README, "Policies")."""
    workspace = Workspace(str(tmp_path))
    config = make_demo.MakeDemoConfig(task="hang_mug", width=106, height=60)
    demo_path = make_demo.run(config, workspace, progress=False)["demos"][0]
    expert = replay_demo(demo_path)
    assert expert.success
    demo = load_demo(demo_path)
    generation = GenerationConfig(num_points=256, table_margin=0.005)
    zarr_path = write_source_zarr([demo], tmp_path / "source.zarr", generation)
    observation = ObservationConfig(num_points=32)
    fit = dataclasses.replace(
        TABLE_FIT, steps=3000, steps_per_call=750, checkpoint_every=0, batch_size=16,
        learning_rate=3e-3, warmup_steps=20, action_frame="absolute",
        model=dataclasses.replace(TABLE_FIT.model, heads=2, state_width=16,
                                  prediction="sample"))
    (policy,), _ = train_population([Member(load_episodes([zarr_path], observation), 0)],
                                    fit, observation, inference_steps=10, progress=False)

    cases, views = rollout_cases("hang_mug", [demo_path],
                                 [shape_of("mug", DEFAULT_SEEDS["mug"])])
    controller = PolicyController(policy, observation, generation, views,
                                  jax.random.PRNGKey(0), gripper_deadband=0.005)
    result, = run_rollouts(cases, controller, policy.obs_horizon, policy.n_action_steps)
    print(f"closed loop: success {result.success}, {result.verdict.details.get('message')}")
    # Along the demo's path: each executed EE position's distance to the nearest demo
    # position. Path, not timing: the policy may run slower or faster than the demo.
    executed, recorded = result.actions[:, :3, 3], demo.actions[:, :3, 3]
    gaps = np.linalg.norm(executed[:, None] - recorded[None], axis=-1).min(1)
    approach = gaps[:expert.attach]
    print(f"path gap mm: median {1e3 * np.median(gaps):.1f}, approach max "
          f"{1e3 * approach.max():.1f}")
    assert np.median(approach) < 0.005 and approach.max() < 0.012
    assert np.median(gaps) < 0.005
