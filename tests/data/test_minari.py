"""Minari datasets in and out (``c2l_rl.data.minari``), and the offline methods on them.

* ``to_minari`` then ``minari.load_dataset`` / ``from_minari`` loses nothing (every key, dtype and the
  padding), by id, path, ``MinariDataset`` and torchrl ``MinariExperienceReplay``; the restored
  ``sim_state`` still replays the simulator exactly.
* A dataset made locally with ``minari.DataCollector`` (HalfCheetah-v5, a linear expert under 3-TCN
  confounding, ``sim_state`` recorded by ``sim_state_step_callback``) runs through Stage I (it finds the
  valid lag 2) and C2L* (closer to the expert than BC); without ``sim_state`` C2L / DoubIL refuse it.

Every dataset lives under a per-test ``MINARI_DATASETS_PATH``; nothing is downloaded.
"""
from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
import torch

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")
pytest.importorskip("mujoco")

import gymnasium as gym  # noqa: E402
from minari.data_collector import EpisodeBuffer  # noqa: E402

from c2l_rl import find_valid_iv, make_env, resample_from_iv, restore_sim_state  # noqa: E402
from c2l_rl.data.collection import collect_demonstrations  # noqa: E402
from c2l_rl.data.minari import CARD_FORMAT, NoSimStateWarning, from_minari, sim_state_step_callback, to_minari  # noqa: E402
from c2l_rl.training.methods import train_policy  # noqa: E402
from c2l_rl.transforms.iv import IVFinder  # noqa: E402

CONFOUNDING = dict(duration=3, distribution="normal", scale=0.3)
METADATA = {"expert": {"kind": "random linear tanh", "seed": 0}, "confounding": CONFOUNDING, "seed": 0}


@pytest.fixture(autouse=True)
def local_minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))

    def no_download(*args, **kwargs):
        raise AssertionError("a test tried to download a Minari dataset")

    monkeypatch.setattr(minari, "download_dataset", no_download)
    return root


def _linear_tanh_policy(obs_dim: int, action_dim: int, *, seed: int, gain: float):
    from tensordict.nn import TensorDictModule
    from torch import nn

    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(obs_dim, action_dim), nn.Tanh())
    with torch.no_grad():
        net[0].weight.mul_(gain)
        net[0].bias.zero_()
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


@pytest.fixture(scope="module")
def hopper_demos():
    """Confounded Hopper demonstrations: early terminations, so rows of different lengths and padding."""
    policy = _linear_tanh_policy(11, 3, seed=0, gain=0.05)
    return collect_demonstrations("Hopper-v5", policy, 6, max_steps=60, seed=0, confounding=CONFOUNDING)


def assert_same(back, data):
    assert back.batch_size == data.batch_size
    assert set(back.keys(True, True)) == set(data.keys(True, True))
    for key in data.keys(True, True):
        assert back[key].dtype == data[key].dtype, key
        assert torch.equal(back[key], data[key]), f"{key} differs"


# ------------------------------------------------------------------ out and back in
def test_round_trip_loses_nothing_and_the_card_says_how_it_was_made(hopper_demos, local_minari_root):
    data = hopper_demos
    lengths = data["collector", "mask"].sum(1)
    assert len(set(lengths.tolist())) > 1, "the test needs padding"
    written = to_minari(data, "c2l/hopper-tcn3-v0", env_name="Hopper-v5", metadata=METADATA,
                        description="Hopper under 3-TCN confounding.")
    loaded = minari.load_dataset("c2l/hopper-tcn3-v0")
    assert loaded.total_episodes == 6 and loaded.total_steps == int(lengths.sum())
    episode = loaded[2]
    length = int(lengths[2])
    np.testing.assert_array_equal(episode.observations[:length], data["observation"][2, :length].numpy())
    np.testing.assert_array_equal(episode.observations[length], data["next", "observation"][2, length - 1].numpy())
    np.testing.assert_array_equal(episode.actions, data["action"][2, :length].numpy())
    for name in ("sim_state", "expert_action", "confounder", "executed_action", "confounding_noise"):
        np.testing.assert_array_equal(episode.infos[name][:length], data[name][2, :length].numpy())
    np.testing.assert_array_equal(episode.infos["sim_state"][length], data["next", "sim_state"][2, length - 1].numpy())

    metadata = loaded.storage.metadata
    description = metadata["description"]
    assert description.startswith("Hopper under 3-TCN confounding.")
    for fact in ("6 trajectories", "Hopper-v5", "sim_state", "expert_action", "confounder", "executed_action",
                 '"duration": 3', "random linear tanh"):
        assert fact in description, fact
    card = metadata["c2l_rl"]
    assert card["format"] == CARD_FORMAT and card["metadata"] == METADATA and card["env_name"] == "Hopper-v5"
    assert loaded.env_spec is not None and loaded.env_spec.id == "Hopper-v5"

    for source in ("c2l/hopper-tcn3-v0", local_minari_root / "c2l/hopper-tcn3-v0", written, loaded):
        assert_same(from_minari(source), data)


def test_restored_sim_state_from_minari_replays_the_simulator(hopper_demos):
    to_minari(hopper_demos, "c2l/hopper-replay-v0", env_name="Hopper-v5")
    data = from_minari("c2l/hopper-replay-v0")
    env = make_env("Hopper-v5", seed=0)
    mask = data["collector", "mask"]
    for n, t in mask.nonzero()[::7].tolist():
        td = restore_sim_state(env, data["sim_state"][n, t])
        assert torch.equal(td["observation"], data["observation"][n, t])
        td["action"] = data["executed_action"][n, t]
        nxt = env.step(td)["next"]
        assert (nxt["observation"] - data["next", "observation"][n, t]).abs().max() <= 1e-6


def test_subsets_flat_steps_and_filtered_datasets_keep_their_trajectories(hopper_demos):
    part = hopper_demos[3:5]
    assert part["collector", "traj_ids"][:, 0].tolist() == [3, 4]
    to_minari(part, "c2l/part-v0")
    assert_same(from_minari("c2l/part-v0"), part)
    # flat [M] steps (a replay buffer's layout) are written per trajectory and read back as [N, T]
    to_minari(hopper_demos[hopper_demos["collector", "mask"]], "c2l/flat-v0")
    assert_same(from_minari("c2l/flat-v0"), hopper_demos)
    filtered = minari.load_dataset("c2l/flat-v0").filter_episodes(lambda episode: episode.id in (1, 4))
    back = from_minari(filtered)
    assert back["collector", "traj_ids"][:, 0].tolist() == [1, 4]
    assert torch.equal(back["sim_state"][1, :3], hopper_demos["sim_state"][4, :3])


def test_torchrl_minari_experience_replay_is_read_losslessly(hopper_demos, tmp_path):
    from torchrl.data.datasets import MinariExperienceReplay

    to_minari(hopper_demos, "c2l/hopper-rb-v0", env_name="Hopper-v5")
    for split in (False, True):
        rb = MinariExperienceReplay("c2l/hopper-rb-v0", batch_size=8, root=tmp_path / f"cache{split}",
                                    download=False, load_from_local_minari=True, split_trajs=split)
        back, meta = from_minari(rb, return_metadata=True)
        assert meta["source"] == "torchrl.MinariExperienceReplay"
        assert_same(back, hopper_demos)


def test_torchrl_storage_layout_is_converted(hopper_demos, tmp_path):
    # torchrl 0.14.1 leaves its storage empty (zeros); with its content in place and no source dataset
    # to fall back on, the buffer's own layout (flat "episode" blocks, or split rows) is converted.
    from torchrl.data.datasets import MinariExperienceReplay

    data = hopper_demos
    to_minari(data, "c2l/hopper-rb2-v0", env_name="Hopper-v5")
    mask = data["collector", "mask"]
    flat = data[mask]
    for split in (False, True):
        rb = MinariExperienceReplay("c2l/hopper-rb2-v0", batch_size=8, root=tmp_path / f"cache{split}",
                                    download=False, load_from_local_minari=True, split_trajs=split)
        storage = rb._storage._storage.clone()  # a plain copy: torchrl's leaves share memory
        real = storage["mask"].bool().clone() if split else slice(None)
        content = {key: flat[key] for key in ("observation", "action", ("next", "observation"), ("next", "reward"),
                                               ("next", "terminated"), ("next", "truncated"), ("next", "done"))}
        content.update({("info", "sim_state"): flat["sim_state"], ("next", "info", "sim_state"): flat["next", "sim_state"],
                        "episode": flat["collector", "traj_ids"]})
        for key, value in content.items():
            storage[key][real] = value.to(storage[key].dtype)
        rb._storage._storage = storage
        del rb.metadata["data_path"]
        back = from_minari(rb)
        for key in ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                    "sim_state", ("next", "sim_state"), ("collector", "mask"), ("collector", "traj_ids")):
            assert torch.equal(back[key], data[key]), key
        if not split:  # what torchrl 0.14.1 actually leaves, without the source dataset: a clear error
            rb._storage._storage = storage.zero_()
            with pytest.raises(ValueError, match="holds only zeros"):
                from_minari(rb)


# ------------------------------------------------------------------ foreign datasets
def _foreign_dataset(dataset_id: str, *, with_state: bool):
    """A Minari dataset written the way other tools write them: float64 data, gym infos, no c2l card."""
    rng = np.random.default_rng(0)
    buffers = []
    for i, length in enumerate((5, 9)):
        infos = {"x_position": rng.normal(size=length + 1)}
        if with_state:
            infos["qpos"] = rng.normal(size=(length + 1, 3))
            infos["qvel"] = rng.normal(size=(length + 1, 2))
        buffers.append(EpisodeBuffer(
            id=i, observations=rng.normal(size=(length + 1, 4)), actions=rng.uniform(-1, 1, (length, 2)),
            rewards=rng.normal(size=length), terminations=np.eye(length, dtype=bool)[-1] * (i == 0),
            truncations=np.eye(length, dtype=bool)[-1] * (i == 1), infos=infos,
        ))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, observation_space=gym.spaces.Box(-np.inf, np.inf, (4,), np.float64),
            action_space=gym.spaces.Box(-1, 1, (2,), np.float64))


def test_foreign_dataset_without_state_warns_and_says_which_methods_run():
    dataset = _foreign_dataset("other/plain-v0", with_state=False)
    with pytest.warns(NoSimStateWarning, match=r"no simulator state.*C2L\*.*C2L and DoubIL need 'sim_state'"):
        data, meta = from_minari("other/plain-v0", return_metadata=True)
    assert meta["has_sim_state"] is False and "no sim_state" in meta["warning"]
    assert meta["unused_infos"] == ["x_position"] and meta["card"] is None
    assert "sim_state" not in data.keys()
    assert data.shape == (2, 9) and data["collector", "mask"].sum(1).tolist() == [5, 9]
    assert data["collector", "traj_ids"][0].tolist() == [0] * 5 + [-1] * 4
    assert data["observation"].dtype == torch.float32 and data["next", "reward"].shape == (2, 9, 1)
    episode = dataset[1]
    np.testing.assert_allclose(data["next", "observation"][1].numpy(), episode.observations[1:], rtol=1e-6)
    assert data["next", "done"][:, :, 0].sum(1).tolist() == [1, 1]
    assert data["next", "terminated"][0, 4, 0] and data["next", "truncated"][1, 8, 0]
    assert not data["done"].any() and not data["observation"][0, 5:].any(), "padding is zeros"


def test_keys_map_foreign_infos_root_and_next():
    dataset = _foreign_dataset("other/state-v0", with_state=True)
    data = from_minari(dataset, keys={"sim_state": ["qpos", "qvel"], "x": "x_position", ("next", "x"): "x_position"})
    episode = dataset[0]
    expected = np.concatenate([episode.infos["qpos"], episode.infos["qvel"]], axis=-1)
    np.testing.assert_array_equal(data["sim_state"][0, :5].numpy(), expected[:5])
    np.testing.assert_array_equal(data["next", "sim_state"][0, :5].numpy(), expected[1:])
    assert data["sim_state"].dtype == torch.float64
    np.testing.assert_array_equal(data["x"][0, :5].numpy(), episode.infos["x_position"][:5])
    np.testing.assert_array_equal(data["next", "x"][0, :5].numpy(), episode.infos["x_position"][1:])
    with pytest.warns(NoSimStateWarning):
        dropped = from_minari(dataset, keys={"sim_state": None})
    assert "sim_state" not in dropped.keys()
    with pytest.raises(ValueError, match="no infos entry 'nope'"):
        from_minari(dataset, keys={"sim_state": "nope"})
    with pytest.raises(ValueError, match="cannot redefine 'observation'"):
        from_minari(dataset, keys={"observation": "x_position"})


def test_nothing_is_downloaded_and_bad_inputs_are_explained(hopper_demos, tmp_path):
    with pytest.raises(ValueError, match=r"No local Minari dataset 'D4RL/door/human-v2'.*nothing is downloaded"):
        from_minari("D4RL/door/human-v2")
    with pytest.raises(ValueError, match="neither a Minari dataset folder"):
        from_minari(tmp_path)
    with pytest.raises(ValueError, match="MinariExperienceReplay"):
        from_minari(42)
    with pytest.raises(ValueError, match=r"name-v<version>"):
        to_minari(hopper_demos, "no-version")
    to_minari(hopper_demos, "c2l/once-v0")
    with pytest.raises(ValueError, match="overwrite=True"):
        to_minari(hopper_demos, "c2l/once-v0")
    shorter = hopper_demos[:2].clone()
    to_minari(shorter, "c2l/once-v0", overwrite=True)
    assert minari.load_dataset("c2l/once-v0").total_episodes == 2
    with pytest.raises(ValueError, match="JSON"):
        to_minari(hopper_demos, "c2l/json-v0", metadata={"policy": object()})
    with pytest.raises(ValueError, match=r"needs the keys \['next/reward'\]"):
        to_minari(hopper_demos.exclude(("next", "reward")), "c2l/keys-v0")


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_a_corrupted_data_file_names_the_dataset_and_its_folder(hopper_demos, local_minari_root, damage):
    to_minari(hopper_demos, "c2l/damaged-v0")
    data_file = local_minari_root / "c2l" / "damaged-v0" / "data" / "main_data.hdf5"
    content = data_file.read_bytes()
    data_file.write_bytes(b"not an hdf5 file" * 64 if damage == "garbage" else content[: len(content) // 2])
    for source in ("c2l/damaged-v0", local_minari_root / "c2l" / "damaged-v0"):
        with pytest.raises(ValueError, match=r"Cannot read the Minari dataset .*damaged-v0.* corrupted or truncated"):
            from_minari(source)


def test_to_minari_other_root(hopper_demos, tmp_path):
    other = tmp_path / "elsewhere"
    to_minari(hopper_demos, "c2l/rooted-v0", root=other)
    assert (other / "c2l" / "rooted-v0" / "data" / "metadata.json").exists()
    with pytest.raises(ValueError, match="No local Minari dataset"):
        from_minari("c2l/rooted-v0")  # not in the default root
    assert_same(from_minari("c2l/rooted-v0", root=other), hopper_demos)


# ------------------------------------------------------------------ collected with Minari, then offline methods
_W_SEED, _GAIN, _SCALE, _DURATION = 0, 0.05, 0.5, 3


def _confounded_linear_episodes(env, num_episodes: int, max_steps: int):
    """Drives ``env`` with a linear expert ``W s`` plus 3-TCN Laplace confounding; returns W."""
    rng = np.random.default_rng(_W_SEED)
    weight = rng.normal(0, _GAIN, (6, 17))
    for episode in range(num_episodes):
        obs, _ = env.reset(seed=episode)
        u = list(rng.laplace(0, _SCALE / np.sqrt(2), _DURATION))
        for _ in range(max_steps):
            u = u[1:] + [rng.laplace(0, _SCALE / np.sqrt(2))]
            obs, _, terminated, truncated, _ = env.step((weight @ obs + sum(u)).astype(np.float32))
            if terminated or truncated:
                break
    return weight


def _buffers_dataset(dataset_id: str, num_episodes: int = 10, max_steps: int = 200):
    """What ``minari.DataCollector`` writes, without its jax dependency: the same callback, same episodes."""
    callback = sim_state_step_callback()()
    buffers = []

    class Recorder(gym.Wrapper):
        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            step = callback(env=self.env, obs=obs, info=info)
            buffers.append(dict(observations=[step["observation"]], actions=[], rewards=[], terminations=[],
                                truncations=[], infos=[step["info"]]))
            return obs, info

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            step = callback(env=self.env, obs=obs, info=info, action=action, rew=reward,
                            terminated=terminated, truncated=truncated)
            episode = buffers[-1]
            for name, value in (("observations", step["observation"]), ("actions", action), ("rewards", reward),
                                ("terminations", terminated), ("truncations", truncated), ("infos", step["info"])):
                episode[name].append(value)
            return obs, reward, terminated, truncated, info

    env = Recorder(gym.make("HalfCheetah-v5", max_episode_steps=max_steps))
    weight = _confounded_linear_episodes(env, num_episodes, max_steps)
    episodes = [
        EpisodeBuffer(id=i, observations=np.stack(e["observations"]), actions=np.stack(e["actions"]),
                      rewards=np.asarray(e["rewards"]), terminations=np.asarray(e["terminations"]),
                      truncations=np.asarray(e["truncations"]),
                      infos={"sim_state": np.stack([info["sim_state"] for info in e["infos"]])})
        for i, e in enumerate(buffers)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(dataset_id, episodes, env=gym.spec("HalfCheetah-v5"),
                                           observation_space=env.observation_space, action_space=env.action_space)
    return weight


def test_data_collector_with_the_sim_state_callback_matches_and_restores():
    pytest.importorskip("jax", reason="minari.DataCollector needs minari[create] (jax)")
    collector = minari.DataCollector(gym.make("HalfCheetah-v5", max_episode_steps=50),
                                     step_data_callback=sim_state_step_callback(), record_infos=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Action is not in action space": the commanded action is recorded
        _confounded_linear_episodes(collector, 3, 50)
        collector.create_dataset("test/cheetah-collector-v0")
    _buffers_dataset("test/cheetah-buffers-v0", num_episodes=3, max_steps=50)
    data, meta = from_minari("test/cheetah-collector-v0", return_metadata=True)
    assert meta["has_sim_state"] and meta["sim_state_source"] == "sim_state" and data.shape == (3, 50)
    assert_same(from_minari("test/cheetah-buffers-v0"), data)
    env = make_env("HalfCheetah-v5", seed=0)
    assert data["sim_state"].shape[-1] == env.base_env.backend.dim + 2
    for n, t in [(0, 0), (1, 17), (2, 49)]:
        td = restore_sim_state(env, data["sim_state"][n, t])
        assert torch.equal(td["observation"], data["observation"][n, t])
        td["action"] = data["action"][n, t]
        assert (env.step(td)["next", "observation"] - data["next", "observation"][n, t]).abs().max() <= 1e-6


@pytest.fixture(scope="module")
def cheetah_minari(tmp_path_factory):
    """HalfCheetah-v5: 10 x 200 steps of a linear expert under 3-TCN confounding, as a local Minari dataset."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        weight = _buffers_dataset("test/cheetah-tcn3-v0")
        data = from_minari("test/cheetah-tcn3-v0")
    return data, torch.as_tensor(weight)


def _relative_action_error(actor, data, weight) -> float:
    obs = data["observation"][data["collector", "mask"]]
    with torch.no_grad():
        pred = actor.module(obs).double()
    target = obs.double() @ weight.T
    return float(((pred - target) ** 2).sum() / (target**2).sum())


def test_stage1_and_c2l_star_run_offline_on_minari_data(cheetah_minari):
    data, weight = cheetah_minari
    assert data.shape == (10, 200) and data["sim_state"].dtype == torch.float64
    offline = data.exclude("sim_state", ("next", "sim_state"))  # the offline methods never read it
    result = find_valid_iv(offline, max_lag=3, seed=0, regression="linear")  # the expert here is linear
    assert result.lag == _DURATION - 1, result.p_values  # k >= d - 1 is valid; lag 1 is rejected
    cfg = {"train": {"steps": 800}, "minimax": {"warm_start_steps": 200}}
    bc, _ = train_policy("bc", offline, lag=None, env_name="HalfCheetah-v5", cfg=cfg, seed=0, progress=False)
    c2l_star, log = train_policy("c2l_star", offline, lag=result.lag, env_name="HalfCheetah-v5", cfg=cfg, seed=0,
                                 progress=False)
    assert log.steps == 800
    bc_error, c2l_error = _relative_action_error(bc, data, weight), _relative_action_error(c2l_star, data, weight)
    # measured: BC 0.09, C2L* 0.036 (and 0.94 / 0.59, 0.19 / 0.13 with two other data seeds)
    assert c2l_error < 0.6 * bc_error, (bc_error, c2l_error)


_OFFLINE_ERROR = re.compile(r"no 'sim_state'.*(Stage I|BC|ResiduIL).*C2L\*", re.S)


def test_resampling_without_sim_state_says_it_is_missing(cheetah_minari):
    data, _ = cheetah_minari
    offline = IVFinder(lag=1)(data.exclude("sim_state", ("next", "sim_state"))[:2])
    with pytest.raises(ValueError, match="no 'sim_state'"):
        resample_from_iv(make_env("HalfCheetah-v5", seed=0), lambda td: td, offline, num_samples=1, seed=0,
                         action_model="policy")


def test_c2l_and_doubil_without_sim_state_name_the_offline_methods(cheetah_minari):
    data, _ = cheetah_minari
    offline = data.exclude("sim_state", ("next", "sim_state"))[:2]
    with pytest.raises(ValueError, match=_OFFLINE_ERROR):
        resample_from_iv(make_env("HalfCheetah-v5", seed=0), lambda td: td, IVFinder(lag=1)(offline.clone()),
                         num_samples=1, seed=0, action_model="policy")
    for method in ("c2l", "doubil"):
        with pytest.raises(ValueError, match=_OFFLINE_ERROR):
            train_policy(method, offline, lag=2, env_name="HalfCheetah-v5", cfg={"train": {"steps": 2}}, seed=0,
                         progress=False)


def test_card_metadata_is_json():
    # the card is plain JSON in the dataset folder, readable without minari
    expert = make_env("Linear").base_env.expert_policy()
    data = collect_demonstrations("Linear", expert, 2, max_steps=5, seed=0, confounding=dict(duration=2, scale=0.5))
    dataset = to_minari(data, "c2l/card-v0", env_name="Linear", metadata={"seed": 0})
    card = json.loads((dataset.storage.data_path / "metadata.json").read_text())["c2l_rl"]
    assert card["env_name"] == "Linear" and card["shape"] == [2, 5] and card["num_steps"] == 10
    entries = {"/".join(e["key"]): e for e in card["infos"]}
    assert entries["sim_state"] == {"key": ["sim_state"], "root": True, "next": "shared"}
    assert entries["expert_action"]["next"] is None
    assert "minari" in card["versions"]
