"""The dataset reader: windows, omni panoramas and labels against the arrays that were written."""
import json

import numpy as np
import pytest

from collect_expert import Args, dataset_meta
from common.dataset import (DEPTH_SCALE, EpisodeDataset, check_meta_compatible, complete_episodes, depth_to_mm,
                            remove_stale_temporaries, write_episode)
from common.env import STATE_DIM
from common.io import atomic_write_json
from common.world import split_omni

H, W = 8, 12


def _fake_episode(rng, length):
    """Arrays with the dataset's shapes and dtypes; images random so any mix-up shows."""
    return {"pose": rng.normal(size=(length, 3)), "goal_local": rng.normal(size=(length, 2)),
            "goal_world": rng.normal(size=(length, 2)), "state": rng.normal(size=(length, STATE_DIM)),
            "action": rng.uniform(-1, 1, (length, 3)), "executed_action": rng.uniform(-1, 1, (length, 3)),
            "rgb": rng.integers(0, 256, (length, 4, H, W, 3)), "depth_mm": depth_to_mm(rng.uniform(0, 6, (length, 4, H, W))),
            "step": np.arange(length), "success": np.arange(length) == length - 1, "collision": np.zeros(length, bool)}


@pytest.fixture
def split_dir(tmp_path):
    args = Args(image_width=W, image_height=H)
    split = tmp_path / "train"
    split.mkdir()
    rng = np.random.default_rng(0)
    episodes = {}
    for index, length in ((0, 4), (1, 7), (3, 2)):
        episodes[index] = _fake_episode(rng, length)
        write_episode(split, index, episodes[index], {"index": index, "length": length})
    atomic_write_json(split / "meta.json", dataset_meta(args, "train", "sac"))
    (split / ".tmp_episode_000002_999").mkdir()  # a crashed writer's leftovers are ignored
    return split, episodes


def test_reader_returns_what_was_written(split_dir):
    split, episodes = split_dir
    data = EpisodeDataset(split)
    assert len(data) == 4 + 7 + 2 and sorted(complete_episodes(split)) == [0, 1, 3]
    flat = [(i, t) for i in (0, 1, 3) for t in range(len(episodes[i]["step"]))]
    for n, (index, t) in enumerate(flat):
        ep = episodes[index]
        np.testing.assert_allclose(data.action[n], ep["action"][t], rtol=1e-6)
        np.testing.assert_allclose(data.goal_local[n], ep["goal_local"][t], rtol=1e-6)
        rgb, depth = data.views(n)
        np.testing.assert_array_equal(rgb, ep["rgb"][t])
        np.testing.assert_allclose(depth, ep["depth_mm"][t] / DEPTH_SCALE, rtol=1e-6)
        np.testing.assert_array_equal(split_omni(data.omni_depth(n)), depth)
        window = data.front_rgb_window(n, 5)
        assert window.shape == (5, H, W, 3)
        expected = [ep["rgb"][max(s, 0), 0] for s in range(t - 4, t + 1)]  # padded with frame 0
        np.testing.assert_array_equal(window, np.stack(expected))
    with pytest.raises(IndexError, match="13"):
        data.views(13)


def test_depth_is_stored_to_the_millimetre():
    depth = np.array([0.0, 0.0004, 0.0006, 1.2345, 6.0])
    np.testing.assert_array_equal(depth_to_mm(depth), [0, 0, 1, 1234, 6000])
    assert np.abs(depth_to_mm(depth) / DEPTH_SCALE - depth).max() <= 0.5 / DEPTH_SCALE


def test_a_wrong_array_shape_is_named(split_dir):
    split, _ = split_dir
    np.save(split / "episode_000001" / "action.npy", np.zeros((7, 2), np.float32))
    with pytest.raises(ValueError, match=r"episode_000001/action.npy.*float32\[7, 3\]"):
        EpisodeDataset(split)


def test_meta_mismatch_names_the_field(split_dir):
    split, _ = split_dir
    meta = json.loads((split / "meta.json").read_text())
    with pytest.raises(ValueError, match="image_height = 8.*image_height = 9"):
        check_meta_compatible(meta, {**meta, "image_height": 9}, split / "meta.json")
    (split / "meta.json").write_text(json.dumps({**meta, "schema_version": 99}))
    with pytest.raises(ValueError, match="schema_version 99"):
        EpisodeDataset(split)


def test_a_truncated_episode_json_is_named_and_not_counted_whole(split_dir):
    split, _ = split_dir
    (split / "episode_000001" / "episode.json").write_text('{"index": 1, "len')  # cut mid-write
    damaged = []
    assert sorted(complete_episodes(split, damaged)) == [0, 3] and damaged == [split / "episode_000001"]
    with pytest.raises(ValueError, match=r"episode_000001/episode.json is unreadable or truncated"):
        EpisodeDataset(split)


def test_shards_remove_only_their_own_temporaries(split_dir):
    split, _ = split_dir
    for name in (".tmp_episode_000004_11", ".tmp_episode_000005_12"):
        (split / name).mkdir()
    remove_stale_temporaries(split, 0, 2)  # shard 0/2 owns the even episodes
    assert sorted(p.name for p in split.glob(".tmp_*")) == [".tmp_episode_000005_12"]
    remove_stale_temporaries(split)  # one shard owns them all
    assert not list(split.glob(".tmp_*"))
