"""The policy's pieces: DP3's sampler semantics, the normaliser, the zarr reader's errors,
the flow network, and population training (vmapped equals separate runs)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import zarr

from shapegen_jax.errors import ConfigError, DatasetError, GenerationError
from shapegen_jax.evaluation.closed_loop import PolicyController, camera_view, jittered
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.writer import EpisodeWriter, pose_rows, rows_to_poses
from shapegen_jax.geometry.transforms import rot_y, rot_z
from shapegen_jax.models.policy import FlowPolicy, PolicyModelConfig, point_features
from shapegen_jax.policy.dataset import (Episodes, ObservationConfig, action_chunks, in_points_frame,
                                         load_episodes, policy_points, read_zarr,
                                         window_indices)
from shapegen_jax.policy.gripper import driven_episode_widths, driven_widths, driver_step
from shapegen_jax.policy.inference import Policy, predict_chunks
from shapegen_jax.policy.population import Member, active_frames, driven_rows, prepared
from shapegen_jax.policy.normalizer import LinearNormalizer
from shapegen_jax.policy.store import load_policy, save_policy
from shapegen_jax.browser.view import open_zarr
from shapegen_jax.runs import eval_policy
from shapegen_jax.runs.workspace import Workspace, quick_config
from shapegen_jax.training.fit_policy import (PolicyData, PolicyFitConfig, fit_policies,
                                              policy_objective, stack_population)
from shapegen_jax.training.loop import bucket_length
from shapegen_jax.world import expert as E
from shapegen_jax.world import scene as W
from shapegen_jax.world.predicates import REASONS
from shapegen_jax.world.recording import DEFAULT_SEEDS
from shapegen_jax.world.render import World
from shapegen_jax.world.replay import ReplayObject, shape_of
from shapegen_jax.world.rollout import RolloutCase, run_rollouts

TINY_MODEL = PolicyModelConfig(width=32, depth=1, heads=2, state_width=16)
TINY_FIT = PolicyFitConfig(steps=6, steps_per_call=3, batch_size=8, warmup_steps=2,
                           obs_horizon=2, horizon=4, n_action_steps=2, model=TINY_MODEL)


def dp3_windows(episode_ends, sequence_length, pad_before, pad_after):
    """DP3's create_indices + sample_sequence, written out as DP3 does (buffer and sample
    ranges, then edge padding), to compare with window_indices."""
    out = []
    start = 0
    for end in episode_ends:
        length = end - start
        for idx in range(-pad_before, length - sequence_length + pad_after + 1):
            buffer_start = max(idx, 0) + start
            buffer_end = min(idx + sequence_length, length) + start
            sample_start = buffer_start - (idx + start)
            sample_end = sample_start + (buffer_end - buffer_start)
            frames = list(range(buffer_start, buffer_end))
            window = [frames[0]] * sample_start + frames \
                + [frames[-1]] * (sequence_length - sample_end)
            out.append(window)
        start = end
    return np.array(out)


@pytest.mark.parametrize("pad", [(1, 7), (0, 0), (3, 2)])
def test_windows_match_dp3_sampler(pad):
    ends = np.array([20, 23, 60])
    ours = window_indices(ends, 16, *pad)
    np.testing.assert_array_equal(ours, dp3_windows(ends, 16, *pad))
    # Every window stays inside its episode.
    episode = np.searchsorted(ends, ours, side="right")
    assert np.all(episode == episode[:, :1])
    with pytest.raises(DatasetError, match="no episode is long enough"):
        window_indices(np.array([3]), 16, 0, 0)


def test_normalizer_round_trip_and_flat_dims():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(100, 4)) * [1, 5, 0, 0.1] + [0, 2, 0.04, -3]
    normalizer = LinearNormalizer.fit(data)
    y = normalizer.normalize(data)
    np.testing.assert_allclose(y[:, [0, 1, 3]].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, [0, 1, 3]].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-7)        # constant: shifted, not scaled
    np.testing.assert_allclose(normalizer.unnormalize(y), data, atol=1e-5)
    again = LinearNormalizer.from_json(normalizer.to_json())
    np.testing.assert_array_equal(again.scale, normalizer.scale)
    with pytest.raises(DatasetError, match="ckpt: needs 'scale' and 'offset'"):
        LinearNormalizer.from_json({"scale": [1.0]}, "ckpt")


def test_slot_limits_give_each_chunk_slot_its_own_range():
    """Chunks whose offsets grow with the slot: per-slot limits map every slot's own
    range to [-1, 1] (per-dimension ones leave slot 1 a tenth of it), and round-trip."""
    rng = np.random.default_rng(0)
    grown = rng.uniform(-1, 1, (200, 3, 2)) * np.array([0.0, 1.0, 10.0])[None, :, None]
    slots = LinearNormalizer.fit(grown, event_dims=2)
    assert slots.scale.shape == (3, 2) and LinearNormalizer.fit(grown).scale.shape == (2,)
    y = slots.normalize(grown)
    np.testing.assert_allclose(y[:, 0], 0.0, atol=1e-7)       # slot 0: flat, shifted only
    for slot in (1, 2):
        np.testing.assert_allclose(np.abs(y[:, slot]).max(0), 1.0, atol=1e-2)
    assert np.abs(LinearNormalizer.fit(grown).normalize(grown)[:, 1]).max() < 0.11
    np.testing.assert_allclose(slots.unnormalize(y), grown, atol=1e-5)
    again = LinearNormalizer.from_json(slots.to_json())
    np.testing.assert_array_equal(again.scale, slots.scale)
    assert again.dim == 2


def write_zarr(path, lengths, num_points=64, seed=0):
    rng = np.random.default_rng(seed)
    writer = EpisodeWriter(path, num_points=num_points)
    for length in lengths:
        poses = np.tile(np.eye(4), (length, 1, 1))
        poses[:, :3, 3] = rng.normal(size=(length, 3)) * 0.1
        points = rng.uniform([-0.2, -0.2, -0.01], [0.2, 0.2, 0.2], (length, num_points, 3))
        writer.add_episode(points.astype(np.float32), poses, rng.uniform(0, 0.08, length), {})
    return path


def test_zarr_reader_and_processing(tmp_path):
    path = write_zarr(tmp_path / "a.zarr", [12, 9])
    points, state, action, ends = read_zarr(path)
    assert points.shape == (21, 64, 3) and ends.tolist() == [12, 21]
    config = ObservationConfig(num_points=16, crop_margin=0.005)
    processed = policy_points(points[:3], config)
    assert processed.shape == (3, 16, 3) and np.all(processed[..., 2] > 0.005)
    episodes = load_episodes([path, path], config, cache_dir=tmp_path / "cache")
    assert episodes.episode_ends.tolist() == [12, 21, 33, 42]
    cached = load_episodes([path], config, cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(cached.points, episodes.points[:21])
    # Bad stores: one line naming the file and field.
    root = zarr.open_group(str(path), mode="a")
    root["meta/episode_ends"][:] = [12, 30]
    with pytest.raises(DatasetError, match=r"a.zarr: meta/episode_ends: ends at 30 frames"):
        read_zarr(path)
    root["meta/episode_ends"][:] = [12, 21]
    state = root["data/state"][:]
    state[5, 2] = np.nan
    root["data/state"][:] = state
    with pytest.raises(DatasetError, match=r"data/state: frame 5 contains NaN"):
        read_zarr(path)
    del root["data/action"]
    with pytest.raises(DatasetError, match="data/action: missing"):
        read_zarr(path)


def test_fresh_policy_predicts_zero_velocity():
    model = FlowPolicy(TINY_MODEL)
    args = (jnp.ones((4, 10)), jnp.array(0.3), jnp.array(0.0), jnp.ones((2, 16, 3)),
            jnp.ones((2, 10)))
    params = jax.jit(model.init)(jax.random.PRNGKey(0), *args)
    np.testing.assert_array_equal(jax.jit(model.apply)(params, *args), 0.0)
    pooled = FlowPolicy(dataclasses.replace(TINY_MODEL, encoder="maxpool"))
    pooled_params = jax.jit(pooled.init)(jax.random.PRNGKey(0), *args)
    assert jax.jit(pooled.apply)(pooled_params, *args).shape == (4, 10)


def test_sample_prediction_is_the_velocity_that_reaches_it():
    """model.prediction "sample": the zero-initialised last layer predicts x1 = 0, so the
    velocity is (0 - x_t) / (1 - t), and one Euler step of it from t lands on x1; the
    objective weights its rows by (1 - t)^2, so its flow loss is the chunk's error."""
    model = FlowPolicy(dataclasses.replace(TINY_MODEL, prediction="sample"))
    x_t = jnp.linspace(-1.0, 1.0, 40).reshape(4, 10)
    args = (x_t, jnp.array(0.3), jnp.array(0.0), jnp.ones((2, 16, 3)), jnp.ones((2, 10)))
    params = jax.jit(model.init)(jax.random.PRNGKey(0), *args)
    velocity = jax.jit(model.apply)(params, *args)
    np.testing.assert_allclose(velocity, -x_t / 0.7, rtol=1e-6)
    np.testing.assert_allclose(x_t + 0.7 * velocity, 0.0, atol=1e-6)
    fit = dataclasses.replace(TINY_FIT, consistency_fraction=0.0,
                              model=dataclasses.replace(TINY_MODEL, prediction="sample"))
    objective = policy_objective(fit, 16, 10)
    data = stack_population([tiny_data(0)])
    row = {name: value[0] for name, value in data.items()}
    batch = jax.jit(objective.sample)(row, jax.random.PRNGKey(0), 0)
    # Jitted: run eagerly, the model and its loss dispatch (and compile) op by op.
    fresh = jax.jit(objective.init)(jax.random.PRNGKey(1))
    total, _ = jax.jit(objective.loss)(fresh, batch, 0)
    # Fresh, it predicts x1 = 0: the loss is the mean square of the chunks.
    np.testing.assert_allclose(total, jnp.mean(batch["actions"] ** 2), rtol=1e-5)
    with pytest.raises(ConfigError, match="prediction: unknown 'noise'"):
        PolicyModelConfig(prediction="noise")


def test_point_features_tell_distance_where_dp3s_first_layer_cannot():
    """DP3's Dense + LayerNorm with a zero bias is blind to a point's distance along its
    ray from the origin; the sinusoidal features are not, and keep xyz first."""
    p = jnp.array([[0.3, -0.1, 0.05]])
    dense = jax.random.normal(jax.random.PRNGKey(0), (3, 8))
    layer_norm = lambda h: (h - h.mean(-1, keepdims=True)) / h.std(-1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(layer_norm(p @ dense), layer_norm(1.05 * p @ dense), atol=1e-5)
    near, far = point_features(p, 6), point_features(1.05 * p, 6)
    assert near.shape == (1, 3 + 6 * 6)
    np.testing.assert_array_equal(near[:, :3], p)
    # The shortest wavelength (1/32 m) turns by 2 pi x 0.0165 / (1/32): far from equal.
    assert float(jnp.abs(layer_norm(near @ jax.random.normal(jax.random.PRNGKey(1), (39, 8)))
                         - layer_norm(far @ jax.random.normal(jax.random.PRNGKey(1), (39, 8))))
                 .max()) > 0.1
    np.testing.assert_array_equal(point_features(p, 0), p)
    # Layout: per coordinate, its 6 sines (then the cosines); x's shortest is index 3 + 5.
    np.testing.assert_allclose(near[0, 3 + 5], np.sin(2 * np.pi * 0.3 * 32), atol=1e-4)


def tiny_data(seed, frames=30, num_points=16, samplings=1):
    rng = np.random.default_rng(seed)
    ends = np.array([frames // 2, frames])
    windows = window_indices(ends, TINY_FIT.horizon, TINY_FIT.pad_before, TINY_FIT.pad_after)
    action = rng.uniform(-1, 1, (frames, 10)).astype(np.float32)
    points = rng.normal(size=(samplings, frames, num_points, 3)).astype(np.float32)
    return PolicyData(points=points,
                      state=rng.uniform(-1, 1, (frames, 10)).astype(np.float32),
                      windows=windows, chunks=action[windows])


def test_population_equals_separate_runs():
    """Two policies trained in one vmapped run equal each trained beside a copy of
    itself instead (the same program, so one compilation): a row's result depends only
    on its own data and seed."""
    data = [tiny_data(0), tiny_data(1)]
    together = fit_policies(data, TINY_FIT, seeds=[3, 4], progress=False)
    for p in range(2):
        alone = fit_policies([data[p], data[p]], TINY_FIT, seeds=[[3, 4][p]] * 2,
                             progress=False)
        np.testing.assert_allclose(together.totals[p], alone.totals[0], rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(together.params),
                        jax.tree_util.tree_leaves(alone.params)):
            np.testing.assert_allclose(np.asarray(a)[p], np.asarray(b)[0], rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(together.terms)) and together.terms.shape == (2, 6, 2)
    assert not np.allclose(together.totals[0], together.totals[1])


def test_padded_rows_sample_only_their_own_windows():
    """A population pads shorter datasets to the longest; a row draws windows below its
    own count, so the padding never reaches a batch."""
    short, long = tiny_data(0, frames=12), tiny_data(1, frames=30)
    stacked = stack_population([short, long])
    assert stacked["windows"].shape[1] == bucket_length(len(long.windows))
    objective = policy_objective(TINY_FIT, 16, 10)
    row = {name: value[0] for name, value in stacked.items()}
    sample = jax.jit(objective.sample)
    drawn = np.concatenate([np.asarray(sample(row, jax.random.PRNGKey(0), s)["actions"])
                            for s in range(20)])                      # [20 B, Tp, A]
    valid = short.chunks                                              # [W, Tp, A]
    matches = (np.abs(drawn[:, None] - valid[None]).max((2, 3)) == 0).any(1)
    assert matches.all()


def test_training_draws_every_sampling_of_a_frame():
    """With K samplings per frame, each observed frame of a batch is one of that frame's
    K clouds (never another frame's), and over a few batches every one is drawn."""
    data = tiny_data(0, samplings=3)
    stacked = stack_population([data])
    row = {name: value[0] for name, value in stacked.items()}
    sample = jax.jit(policy_objective(TINY_FIT, 16, 10).sample)
    used = set()
    for step in range(10):
        batch = sample(row, jax.random.PRNGKey(0), step)
        drawn = np.asarray(batch["points"])                            # [B, To, N, 3]
        # Which (sampling, frame) each observed cloud is, from its first point.
        match = np.all(drawn[:, :, None, None, 0] == data.points[None, None, :, :, 0], -1)
        assert np.all(match.sum((2, 3)) == 1)
        k, t = np.nonzero(match.reshape(-1, *match.shape[2:]))[1:]
        state = np.asarray(batch["state"]).reshape(-1, 10)
        np.testing.assert_array_equal(state, data.state[t])            # the frame's own state
        used.update(k.tolist())
    assert used == {0, 1, 2}


def test_shift_augment_moves_the_scene_and_keeps_the_targets():
    """PolicyFitConfig.shift_augment: every window's points and normalised state position
    move by one horizontal shift (within the bound, z never), the other state columns
    and the relative targets stay; off, the batch is the one drawn without it."""
    data = dataclasses.replace(tiny_data(0), shift_basis=np.concatenate(
        [np.eye(3), np.diag([2.0, 4.0, 8.0]), np.zeros((3, 7))], 1).astype(np.float32))
    row = {name: value[0] for name, value in stack_population([data]).items()}
    plain = jax.jit(policy_objective(TINY_FIT, 16, 10).sample)(row, jax.random.PRNGKey(0), 3)
    moved = jax.jit(policy_objective(dataclasses.replace(TINY_FIT, shift_augment=0.02), 16,
                                     10).sample)(row, jax.random.PRNGKey(0), 3)
    shift = np.asarray(moved["points"] - plain["points"])              # [B, To, N, 3]
    np.testing.assert_allclose(shift, np.broadcast_to(shift[:, :1, :1], shift.shape),
                               atol=1e-6)                              # one per window
    assert np.all(np.abs(shift[..., :2]) <= 0.02 + 1e-6) and np.all(shift[..., 2] == 0)
    assert np.abs(shift[:, 0, 0, :2]).max() > 1e-3
    state = np.asarray(moved["state"] - plain["state"])
    np.testing.assert_allclose(state[..., :3], shift[:, :, 0] * [2.0, 4.0, 8.0], atol=1e-5)
    np.testing.assert_array_equal(state[..., 3:], 0.0)
    for key in ("actions", "noise", "t", "dt"):
        np.testing.assert_array_equal(moved[key], plain[key])
    # Off: the batch of a fit without the option, whatever the basis.
    without = jax.jit(policy_objective(TINY_FIT, 16, 10).sample)(
        {**row, "shift_basis": np.zeros_like(row["shift_basis"])}, jax.random.PRNGKey(0), 3)
    np.testing.assert_array_equal(without["points"], plain["points"])
    with pytest.raises(ConfigError, match="shift_augment: needs action_frame relative"):
        dataclasses.replace(TINY_FIT, shift_augment=0.02, action_frame="absolute")


def test_samplings_are_the_frames_own_clouds(tmp_path):
    """ObservationConfig.samplings: the first sampling is the one a single-sampling load
    makes; the others are other FPS cuts of the same stored cloud (every point one of
    that frame's stored points above the crop, and not all the same points)."""
    path = write_zarr(tmp_path / "a.zarr", [12, 9])
    stored = read_zarr(path)[0][:]
    one = load_episodes([path], ObservationConfig(num_points=16))
    three = load_episodes([path], ObservationConfig(num_points=16, samplings=3))
    np.testing.assert_array_equal(three.points, one.points)
    assert three.samplings.shape == (3, 21, 16, 3) and one.samplings.shape == (1, 21, 16, 3)
    for k in (1, 2):
        cut = three.samplings[k]
        member = np.all(cut[:, :, None] == stored[:, None], -1).any(-1)   # [T, N]
        assert member.all() and np.all(cut[..., 2] > 0.005)
        assert not np.array_equal(cut, three.points)
    with pytest.raises(ConfigError, match="samplings: must be >= 1"):
        ObservationConfig(samplings=0)


def test_resumed_policy_fit_equals_uninterrupted(tmp_path):
    data = [tiny_data(0)]
    config = dataclasses.replace(TINY_FIT, checkpoint_every=3)
    full = fit_policies(data, config, seeds=[0], progress=False)

    def die_at_3(step, total, losses):
        if step == 3:  # after the checkpoint at 3
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_policies(data, config, seeds=[0], checkpoint_dir=tmp_path, on_chunk=die_at_3)
    resumed = fit_policies(data, config, seeds=[0], checkpoint_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(resumed.totals[:, 3:], full.totals[:, 3:])
    for a, b in zip(jax.tree_util.tree_leaves(full.params),
                    jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_inference_shapes_and_units():
    data = [tiny_data(0)]
    result = fit_policies(data, TINY_FIT, seeds=[0], progress=False)
    ema = jax.tree_util.tree_map(lambda leaf: leaf[0], result.params["ema"])
    actions = np.random.default_rng(0).uniform(0, 0.5, (30, 10))
    policy = Policy(model=TINY_MODEL, params=ema,
                    state_normalizer=LinearNormalizer.fit(actions),
                    action_normalizer=LinearNormalizer.fit(actions), obs_horizon=2,
                    horizon=4, n_action_steps=2, num_points=16)
    points, state = data[0].points[0][None, :2].repeat(3, 0), actions[None, :2].repeat(3, 0)
    chunk = predict_chunks(policy, points, state, jax.random.PRNGKey(0))
    assert chunk.shape == (3, 4, 10) and np.all(np.isfinite(chunk))
    # The starting noise: another key gives another chunk; at inference_noise 0 the chunk
    # is the one from x0 = 0 whatever the key, the same for every row of equal inputs.
    assert not np.allclose(chunk, predict_chunks(policy, points, state, jax.random.PRNGKey(1)))
    still = dataclasses.replace(policy, inference_noise=0.0)
    zero = np.asarray(predict_chunks(still, points, state, jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(zero, predict_chunks(still, points, state,
                                                       jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(zero[0], zero[2])


def tiny_policy(num_points=16):
    result = fit_policies([tiny_data(0, num_points=num_points)], TINY_FIT, seeds=[0],
                          progress=False)
    ema = jax.tree_util.tree_map(lambda leaf: leaf[0], result.params["ema"])
    rows = np.random.default_rng(0).uniform(0, 0.5, (30, 10))
    return Policy(model=TINY_MODEL, params=ema, state_normalizer=LinearNormalizer.fit(rows),
                  action_normalizer=LinearNormalizer.fit(rows), obs_horizon=2, horizon=4,
                  n_action_steps=2, num_points=num_points)


def test_saved_policy_round_trip_and_refusals(tmp_path):
    policy = tiny_policy()
    observation = ObservationConfig(num_points=16)
    folder = save_policy(tmp_path / "p" / "seed_0", policy, observation, 10, 0, ["a.zarr"])
    loaded, seen = load_policy(folder)
    assert seen == observation and loaded.horizon == 4 and loaded.n_action_steps == 2
    assert loaded.inference_noise == 1.0
    assert load_policy(folder, inference_noise=0.0)[0].inference_noise == 0.0
    for a, b in zip(jax.tree_util.tree_leaves(policy.params),
                    jax.tree_util.tree_leaves(loaded.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(DatasetError, match="the policy was trained on"):
        load_policy(folder, expect=ObservationConfig(num_points=32))
    record = json.loads((folder / "policy.json").read_text())
    older = {k: v for k, v in record.items() if k != "action_frame"} | {"format_version": 1}
    (folder / "policy.json").write_text(json.dumps(older))
    with pytest.raises(DatasetError, match="format_version 1, this code reads 2"):
        load_policy(folder)
    record["model"]["width"] = 64
    (folder / "policy.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError, match="params.msgpack: does not hold the weights|weight "
                                           "shapes differ"):
        load_policy(folder)
    with pytest.raises(DatasetError, match="policy.json: missing"):
        load_policy(tmp_path)


def test_policy_controls_a_rollout_through_the_generation_observation_path():
    """An (untrained) policy drives a closed-loop rollout: its observations are made by
    generation's crop and sampling and the policy's N_pol processing, its chunks are
    executed, and the verdict is a replay verdict with a known reason."""
    rng = np.random.default_rng(0)
    shape = shape_of("mug", DEFAULT_SEEDS["mug"])
    episode = E.run_expert("hang_mug", shape, rng, time_scale=0.15)
    camera = W.make_camera(64, 36)
    case = RolloutCase(task="hang_mug", camera=camera, layout=episode.layout,
                       obj=ReplayObject(shape), start_pose=episode.object_poses["mug"][0],
                       static={}, start_action=episode.actions[0],
                       start_width=float(episode.gripper[0]), max_steps=9)
    policy = tiny_policy()
    view = camera_view(World(camera, episode.layout))
    controller = PolicyController(policy, ObservationConfig(num_points=16),
                                  GenerationConfig(num_points=256), [view], jax.random.PRNGKey(0))
    result, = run_rollouts([case], controller, policy.obs_horizon, policy.n_action_steps)
    assert result.actions.shape == (9, 4, 4) and result.gripper.shape == (9,)
    rotations = result.actions[1:, :3, :3]                  # Gram-Schmidt: proper rotations
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, 1, 2),
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-6)
    assert not result.success and result.verdict.reason in REASONS
    assert controller.frames >= 5


def test_eval_policy_quick_reports_cells(tmp_path):
    """eval_policy on a saved (untrained) policy: every rollout is judged, per test
    object and per layout, and the figure and the rollouts zarr (for the viewer) are
    written."""
    workspace = Workspace(str(tmp_path), quick=True)
    policy = tiny_policy()
    folder = save_policy(tmp_path / "policies" / "quick" / "hang_mug" / "seed_0", policy,
                         ObservationConfig(num_points=16), 10, 0, [], {"stored_points": 256})
    config = quick_config(eval_policy.EvalPolicyConfig(task="hang_mug"), eval_policy.QUICK)
    metrics = eval_policy.run(config, workspace, progress=False)
    entry = metrics["policies"]["seed_0"]
    assert entry["total"] == 1 and entry["per_instance"] == [entry["success"]]
    assert sum(entry["reasons"].values()) == 1 - entry["success"]
    assert entry["rollouts"][0]["steps"] > 1
    offsets = [r["grasp_offset_mm"] for r in entry["rollouts"]]
    assert entry["grasp_offset_mm"]["grasped"] == sum(o is not None for o in offsets)
    out = tmp_path / "results" / "quick" / "eval_policy_hang_mug"
    assert (out / "rollout.png").is_file()
    rollouts = open_zarr(out / "rollouts_seed_0.zarr")
    assert rollouts.num_episodes == 1 and rollouts.metadata[0]["rollout"] is True
    assert rollouts.metadata[0]["reason"] == entry["rollouts"][0]["reason"]
    assert rollouts.states.shape[1] == 10 and rollouts.clouds.shape[1:] == (256, 3)
    assert folder.name == "seed_0"


def test_writer_state_key_and_delta_actions(tmp_path):
    """state_key agent_pos and action_mode delta: the delta rows integrate back to the
    absolute poses, the policy reader takes agent_pos and refuses deltas, and a store is
    never appended in another mode."""
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, :3] = [rot_z(a) @ rot_y(0.5 * a) for a in rng.uniform(-1, 1, 6)]
    poses[:, :3, 3] = rng.normal(size=(6, 3)) * 0.1
    widths = rng.uniform(0, 0.08, 6)
    points = rng.uniform(0, 0.2, (6, 8, 3)).astype(np.float32)
    writer = EpisodeWriter(tmp_path / "d.zarr", 8, state_key="agent_pos", action_mode="delta")
    writer.add_episode(points, poses, widths)
    root = zarr.open(str(tmp_path / "d.zarr"), mode="r")
    assert "agent_pos" in root["data"] and "state" not in root["data"]
    delta = root["data/action"][:]
    np.testing.assert_allclose(poses[:-1, :3, 3] + delta[:-1, :3], poses[1:, :3, 3], atol=1e-6)
    change = rows_to_poses(np.concatenate([np.zeros((6, 3)), delta[:, 3:9], np.zeros((6, 1))], 1))
    np.testing.assert_allclose(poses[:-1, :3, :3] @ change[:-1, :3, :3], poses[1:, :3, :3],
                               atol=1e-5)
    np.testing.assert_allclose(delta[:-1, 9], widths[1:], atol=1e-7)
    with pytest.raises(DatasetError, match="action_mode delta: this policy predicts absolute"):
        read_zarr(tmp_path / "d.zarr")
    with pytest.raises(GenerationError, match="cannot append agent_pos/absolute/0.0"):
        EpisodeWriter(tmp_path / "d.zarr", 8, append=True, state_key="agent_pos")
    # Nor with another crop above the table than the store's clouds were sampled after.
    with pytest.raises(GenerationError, match="cannot append agent_pos/delta/0.005"):
        EpisodeWriter(tmp_path / "d.zarr", 8, append=True, state_key="agent_pos",
                      action_mode="delta", table_margin=0.005)
    EpisodeWriter(tmp_path / "a.zarr", 8, state_key="agent_pos").add_episode(points, poses, widths)
    _, state, _, _ = read_zarr(tmp_path / "a.zarr")
    np.testing.assert_allclose(state, pose_rows(poses, widths))


def test_relative_chunks_and_the_policy_adds_the_anchor_back():
    """Relative targets are the absolute rows minus the current state's pose columns
    (the width stays absolute); a relative policy's chunks are an absolute policy's
    (same weights, same normalised output) plus that anchor."""
    rng = np.random.default_rng(3)
    state = rng.uniform(-1, 1, (20, 10)).astype(np.float32)
    action = rng.uniform(-1, 1, (20, 10)).astype(np.float32)
    windows = window_indices(np.array([20]), 4, 1, 1)
    absolute = action_chunks(action, state, windows, 2, "absolute")
    relative = action_chunks(action, state, windows, 2, "relative")
    anchor = state[windows[:, 1]]
    np.testing.assert_allclose(relative[..., :9], absolute[..., :9] - anchor[:, None, :9],
                               atol=1e-6)
    np.testing.assert_array_equal(relative[..., 9], absolute[..., 9])
    with pytest.raises(DatasetError, match="action_frame: relative needs"):
        action_chunks(action[:, :7], state[:, :7], windows, 2, "relative")
    with pytest.raises(DatasetError, match="action_frame: unknown 'sideways'"):
        action_chunks(action, state, windows, 2, "sideways")
    policy = tiny_policy()
    moved = dataclasses.replace(policy, action_frame="relative")
    points = rng.normal(size=(3, 2, 16, 3)).astype(np.float32)
    states = rng.uniform(0, 0.5, (3, 2, 10)).astype(np.float32)
    key = jax.random.PRNGKey(1)
    difference = np.asarray(predict_chunks(moved, points, states, key)) - np.asarray(
        predict_chunks(policy, points, states, key))
    expected = np.broadcast_to(states[:, -1:] * np.r_[np.ones(9), 0.0], difference.shape)
    np.testing.assert_allclose(difference, expected, atol=1e-5)


def test_gripper_points_frame_follows_the_end_effector(tmp_path):
    """points_frame gripper: each stored frame's cloud minus that frame's EE position,
    in the dataset and in the controller alike (in_points_frame)."""
    points = np.random.default_rng(0).uniform(-1, 1, (4, 8, 3)).astype(np.float32)
    ee = np.arange(12, dtype=np.float32).reshape(4, 3)
    base = ObservationConfig(num_points=8)
    gripper = ObservationConfig(num_points=8, points_frame="gripper")
    np.testing.assert_array_equal(in_points_frame(points, ee, base), points)
    np.testing.assert_allclose(in_points_frame(points, ee, gripper), points - ee[:, None])
    with pytest.raises(ConfigError, match="points_frame: unknown 'camera'"):
        ObservationConfig(points_frame="camera")


def test_gripper_driver_holds_wander_and_closes_in_one_motion():
    """A width wandering within the band around the held width is held (the world would
    take each widening as a release); a closing ramp is executed late and monotone (not
    a creep while the arm still descends); an opening passes once past the band; band 0
    passes the commands through."""
    wander = np.array([[0.0093, 0.0101, 0.0089, 0.0110, 0.0098]])
    last, narrowest = np.array([0.0092]), np.array([0.0089])
    np.testing.assert_array_equal(driven_widths(wander, last, narrowest, 0.002), 0.0092)
    np.testing.assert_array_equal(driven_widths(wander, last, narrowest, 0.0), wander)
    ramp = np.array([[0.030, 0.027, 0.022, 0.016, 0.011, 0.0092]])
    held = driven_widths(ramp, np.array([0.030]), np.array([0.0092]), 0.004)
    # Half-way from 30 to 9.2 mm is 19.6 mm: the creep to 22 mm is held.
    np.testing.assert_allclose(held, [[0.030, 0.030, 0.030, 0.016, 0.011, 0.011]])
    assert np.all(np.diff(held) <= 0)
    # A creep within the band is held even when it is the whole chunk's narrowing.
    creep = np.array([[0.029, 0.028, 0.027]])
    np.testing.assert_array_equal(driven_widths(creep, np.array([0.030]), np.array([0.027]),
                                                0.004), 0.030)
    opening = driven_widths(ramp[:, ::-1], np.array([0.0092]), np.array([0.0092]), 0.004)
    np.testing.assert_allclose(opening, [[0.0092, 0.0092, 0.016, 0.022, 0.027, 0.027]])


def test_jittered_reset_stays_within_its_bounds():
    """A full reset moves the start pose by at most the shift in x and y and turns it
    about the vertical by at most the yaw; height and tilt are kept."""
    pose = np.eye(4)
    pose[:3, 3] = [0.4, 0.1, 0.02]
    case = RolloutCase(task="hang_mug", camera=None, layout=None, obj=None, start_pose=pose,
                       static={}, start_action=np.eye(4), start_width=0.08, max_steps=3)
    rng = np.random.default_rng(0)
    for _ in range(50):
        moved = jittered(case, rng, 0.002, 1.0).start_pose
        assert np.all(np.abs(moved[:2, 3] - pose[:2, 3]) <= 0.002) and moved[2, 3] == 0.02
        yaw = np.degrees(np.arctan2(moved[1, 0], moved[0, 0]))
        assert abs(yaw) <= 1.0 and np.allclose(moved[2, :3], [0, 0, 1])
        np.testing.assert_allclose(moved[:3, :3] @ moved[:3, :3].T, np.eye(3), atol=1e-12)


def test_local_points_come_from_near_the_gripper():
    """ObservationConfig.local_points: the last L points lie within local_radius of the
    frame's EE position (the L nearest when none does), the others cover the cloud; the
    EE position is required."""
    rng = np.random.default_rng(0)
    clouds = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.3], (2, 2000, 3)).astype(np.float32)
    ee = np.array([[0.1, 0.0, 0.15], [0.0, 0.0, 5.0]], np.float32)   # the second far above it all
    config = ObservationConfig(num_points=32, local_points=12, local_radius=0.05)
    points = policy_points(clouds, config, ee_positions=ee)
    assert points.shape == (2, 32, 3)
    near = np.linalg.norm(points[0, 20:] - ee[0], axis=1)
    assert np.all(near < 0.05)
    assert np.linalg.norm(points[0, :20] - ee[0], axis=1).max() > 0.2
    distance = np.linalg.norm(clouds[1] - ee[1], axis=1)
    nearest = clouds[1][np.argsort(distance)[:12]]
    assert np.all(np.all(points[1, 20:, None] == nearest[None], -1).any(1))
    with pytest.raises(ConfigError, match="local_points: the observation needs"):
        policy_points(clouds, config)
    with pytest.raises(ConfigError, match=r"local_points: 40 is not in \[0, num_points"):
        ObservationConfig(num_points=32, local_points=40)


def demo_widths():
    """A hang demo's widths (m): open, pre-shaped down to 30 mm, closed to 9.2 mm in 8
    frames, held, opened again."""
    return np.concatenate([np.full(5, 0.085), np.linspace(0.085, 0.030, 20), np.full(10, 0.030),
                           np.linspace(0.030, 0.0092, 8), np.full(20, 0.0092),
                           np.linspace(0.0092, 0.030, 8), np.full(5, 0.030)])


def test_driven_episode_widths_replay_the_driver_frame_by_frame():
    """The training widths of width_driver_band: per episode, the driver's rule with the
    least of the next `lookahead` widths as the narrowest to come; episodes do not see
    each other; the closing is one step, at the first frame past half-way of its ramp."""
    widths = demo_widths()
    band, lookahead = 0.005, 15

    def reference(w):
        held, out = w[0], []
        for t in range(len(w)):
            held = float(driver_step(np.array([w[t]]), np.array([held]),
                                     np.array([w[t:t + lookahead].min()]), band)[0])
            out.append(held)
        return np.array(out)

    second = widths[::-1].copy()
    both = driven_episode_widths(np.concatenate([widths, second]),
                                 np.array([len(widths), 2 * len(widths)]), band, lookahead)
    np.testing.assert_array_equal(both[:len(widths)], reference(widths))
    np.testing.assert_array_equal(both[len(widths):], reference(second))
    driven = both[:len(widths)]
    assert set(np.round(driven, 9)) <= set(np.round(widths, 9))   # only recorded widths
    closing = np.arange(35, 43)                                     # the 8-frame ramp
    first_past_half = closing[np.argmax(widths[closing] < 0.5 * (0.030 + 0.0092))]
    np.testing.assert_array_equal(driven[35:first_past_half], 0.030)   # held open till then
    assert driven[first_past_half] == widths[first_past_half]
    assert 0.0092 <= driven[50] < 0.0092 + band                       # closed to within the band
    np.testing.assert_array_equal(driven_episode_widths(widths, np.array([len(widths)]), 0.0,
                                                        lookahead), widths)
    # The chunk driver of the rollouts is the same rule with one narrowest per chunk.
    chunk = driven_widths(widths[None, 1:9], widths[:1], widths[1:16].min(keepdims=True), band)
    assert chunk.shape == (1, 8)


def test_population_trains_on_driven_widths():
    """PolicyFitConfig.width_driver_band replaces the state's and the action's width
    columns (action[t] is the row of t + 1) before the normalisers are fitted."""
    widths = demo_widths()
    frames = len(widths)
    state = np.zeros((frames, 10), np.float32)
    state[:, -1] = widths
    action = np.concatenate([state[1:], state[-1:]])
    episodes = Episodes(points=np.zeros((frames, 8, 3), np.float32), state=state,
                        action=action, episode_ends=np.array([frames]), sources=["a"])
    fit = dataclasses.replace(TINY_FIT, width_driver_band=0.005)
    driven_state, driven_action = driven_rows(state, action, np.array([frames]), fit)
    expected = driven_episode_widths(state[:, -1], np.array([frames]), 0.005,
                                     fit.horizon - fit.obs_horizon + 1)
    np.testing.assert_allclose(driven_state[:, -1], expected, atol=1e-7)
    np.testing.assert_allclose(driven_action[:-1, -1], expected[1:], atol=1e-7)
    assert not np.allclose(driven_state[:, -1], widths)
    data, state_norm, _ = prepared(Member(episodes, 0), fit)
    np.testing.assert_allclose(state_norm.unnormalize(data.state)[:, -1], expected, atol=1e-6)
    with pytest.raises(ConfigError, match="width_driver_band: must be >= 0"):
        dataclasses.replace(TINY_FIT, width_driver_band=-1.0)


def test_idle_frames_are_dropped_and_the_chain_stays_consistent():
    """PolicyFitConfig.idle_tolerance: frames whose action row equals their state row
    (holds) leave the training data, each episode keeps its last frame, the episodes'
    ends follow, and every kept frame's action is the state of the next kept frame."""
    z = np.concatenate([np.full(5, 0.2), np.linspace(0.2, 0.1, 11)[1:], np.full(6, 0.1),
                        np.linspace(0.1, 0.15, 6)[1:], np.full(3, 0.15)])
    lengths = [len(z), 12]
    state = np.zeros((sum(lengths), 10), np.float32)
    state[:len(z), 2], state[len(z):, 2] = z, np.linspace(0.3, 0.2, 12)
    state[:, -1] = 0.085
    nxt = np.concatenate([state[1:], state[-1:]])
    ends = np.cumsum(lengths)
    action = nxt.copy()
    action[ends - 1] = state[ends - 1]        # an episode's last row repeats itself
    keep = active_frames(state, action, ends, 1e-6)
    assert keep[ends - 1].all()
    # The first episode's holds go: 4 of the first 5 frames (the fifth moves on), the
    # arrival at the bottom and 5 of the 6 there, the arrival at the top and the 3 there
    # but the episode's last frame.
    assert keep[:len(z)].sum() == len(z) - 4 - 6 - 3
    assert keep[len(z):].all()                # the second moves in every frame
    kept = np.flatnonzero(keep)
    for first, second in zip(kept[:-1], kept[1:]):
        if first not in ends - 1:
            np.testing.assert_allclose(action[first], state[second], atol=1e-6)
    frames = len(state)
    episodes = Episodes(points=np.arange(frames, dtype=np.float32)[:, None, None]
                        * np.ones((1, 8, 3), np.float32), state=state, action=action,
                        episode_ends=ends, sources=["a", "b"])
    data, state_norm, _ = prepared(Member(episodes, 0), dataclasses.replace(
        TINY_FIT, idle_tolerance=1e-6))
    np.testing.assert_allclose(state_norm.unnormalize(data.state), state[keep], atol=1e-6)
    np.testing.assert_array_equal(data.points[0, :, 0, 0], kept)   # the clouds follow
    assert data.windows.max() == keep.sum() - 1
    with pytest.raises(ConfigError, match="idle_tolerance: must be >= 0"):
        dataclasses.replace(TINY_FIT, idle_tolerance=-1.0)
