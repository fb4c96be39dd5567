"""Replay buffers: sequence sampling, the on-disk format, and fusion."""

import json
from collections import Counter

import numpy as np
import pytest

from endonav.agents import buffer as buffer_mod
from endonav.agents.buffer import BufferFileError, ReplayBuffer, fuse, read_manifest

EP_LEN = (5, 7, 3)  # three environments with different episode lengths


def collect(buf: ReplayBuffer, steps: int, offset: float = 0.0, task: int = 0) -> None:
    """Interleaved vector-env steps. obs = (env, episode of that env, step in episode, offset);
    env 2's episodes terminate, the others are truncated."""
    E = len(EP_LEN)
    episode, t = np.zeros(E), np.zeros(E)
    for _ in range(steps):
        obs = np.stack([np.arange(E), episode, t, np.full(E, offset)], 1)
        nxt = obs.copy()
        nxt[:, 2] += 1
        end = t + 1 == np.array(EP_LEN)
        buf.add(
            obs,
            obs[:, 2:3] / 10,
            obs[:, 2] + offset,
            nxt,
            terminated=end & (np.arange(E) == 2),
            truncated=end & (np.arange(E) != 2),
            task_id=np.full(E, task),
        )
        t = np.where(end, 0, t + 1)
        episode += end


def test_sequences_never_cross_an_episode_end():
    buf = ReplayBuffer(4, 1, capacity=1000, seed=1)
    collect(buf, 40)
    b = buf.sample(512, horizon=3, history=2)
    obs = b.obs.numpy()  # [H+1, B, 4]
    env, episode, step = obs[..., 0], obs[..., 1], obs[..., 2]
    assert (env == env[0]).all() and (episode == episode[0]).all()
    assert (np.diff(step, axis=0) == 1).all()  # consecutive steps of one episode
    assert np.allclose(b.action[..., 0].numpy() * 10, step[:-1])  # actions line up
    # the burn-in history: min(2, step) earlier observations of the same episode
    pos0 = b.pos[:, 0].numpy()
    assert (pos0 == np.minimum(2, step[0])).all()
    seq = b.obs_seq.numpy()
    for i in range(512):
        hist = seq[i, : pos0[i]]
        assert (hist[:, 1] == episode[0, i]).all() and (hist[:, 0] == env[0, i]).all()
        assert (hist[:, 2] == step[0, i] - pos0[i] + np.arange(pos0[i])).all()
    # every episode length allows some start; env 2 (length 3) only at step 0
    starts = Counter(zip(env[0].astype(int), step[0].astype(int), strict=True))
    assert {s for (e, s) in starts if e == 2} == {0}
    assert max(s for (e, s) in starts if e == 1) == 4


def test_sequences_stay_valid_after_the_ring_wraps():
    buf = ReplayBuffer(4, 1, capacity=23, seed=2)
    collect(buf, 60)  # many evictions, episodes split across the ring's end
    b = buf.sample(256, horizon=2, history=3)
    obs = b.obs.numpy()
    assert (obs[..., 0] == obs[0, :, 0]).all() and (obs[..., 1] == obs[0, :, 1]).all()
    assert (np.diff(obs[..., 2], axis=0) == 1).all()
    seq, pos0 = b.obs_seq.numpy(), b.pos[:, 0].numpy()
    for i in range(256):
        assert (seq[i, : pos0[i], 1] == obs[0, i, 1]).all()


def test_save_load_round_trip_keeps_everything_and_the_layout(tmp_path):
    buf = ReplayBuffer(4, 1, capacity=30, seed=3)
    collect(buf, 25)  # wrapped ring plus in-flight fragments
    buf.save(tmp_path / "b", chunk_size=8)
    back = ReplayBuffer.load(tmp_path / "b")
    for k in buf.data:
        assert np.array_equal(buf.data[k].numpy(), back.data[k].numpy()), k
    assert (back.size, back.head, back.uuid) == (buf.size, buf.head, buf.uuid)
    # the same batches come out, and in-flight episodes continue where they were
    assert np.array_equal(buf.sample(32, 2).obs.numpy(), back.sample(32, 2).obs.numpy())
    for b in (buf, back):
        collect(b, 10, offset=1.0)
    for k in buf.data:
        assert np.array_equal(buf.data[k].numpy(), back.data[k].numpy()), k
    m = read_manifest(tmp_path / "b")
    assert m["num_transitions"] == buf.size and len({c["file"] for c in m["chunks"]}) > 12


def test_corrupted_chunk_raises_a_clear_error_naming_the_file(tmp_path):
    buf = ReplayBuffer(4, 1, capacity=100)
    collect(buf, 30)
    buf.save(tmp_path / "b")
    f = tmp_path / "b" / "reward-000000.npy"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(BufferFileError, match=r"reward-000000\.npy.*checksum"):
        ReplayBuffer.load(tmp_path / "b")
    with pytest.raises(BufferFileError, match=r"reward-000000\.npy"):
        fuse([tmp_path / "b"], tmp_path / "fused")
    assert not (tmp_path / "fused").exists()  # a failed fuse leaves nothing that looks whole


def test_missing_or_malformed_files_are_named(tmp_path):
    buf = ReplayBuffer(4, 1, capacity=100)
    collect(buf, 30)
    buf.save(tmp_path / "b")
    (tmp_path / "b" / "obs-000000.npy").unlink()
    with pytest.raises(BufferFileError, match=r"obs-000000\.npy.*missing"):
        ReplayBuffer.load(tmp_path / "b")
    (tmp_path / "b" / "manifest.json").write_text("{not json")
    with pytest.raises(BufferFileError, match=r"manifest\.json.*JSON"):
        ReplayBuffer.load(tmp_path / "b")
    with pytest.raises(BufferFileError, match="no manifest.json"):
        ReplayBuffer.load(tmp_path / "nothing-here")


def test_a_crash_while_saving_leaves_the_old_buffer_intact(tmp_path, monkeypatch):
    buf = ReplayBuffer(4, 1, capacity=100)
    collect(buf, 12)
    buf.save(tmp_path / "b")
    before = read_manifest(tmp_path / "b")["num_transitions"]
    collect(buf, 12)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(buffer_mod, "_write_json", crash)
    with pytest.raises(OSError, match="disk full"):
        buf.save(tmp_path / "b")
    assert read_manifest(tmp_path / "b")["num_transitions"] == before
    assert ReplayBuffer.load(tmp_path / "b").size == before
    assert [p.name for p in tmp_path.iterdir()] == ["b"]  # no temporary left behind


def test_fuse_holds_every_parent_transition_exactly_once_with_provenance(tmp_path):
    parents = []
    for i, steps in enumerate((31, 17, 24)):
        b = ReplayBuffer(4, 1, capacity=500, seed=i)
        collect(b, steps, offset=float(i), task=i)
        b.flush()
        b.save(tmp_path / f"p{i}", chunk_size=5)
        parents.append(b)
    fuse([tmp_path / "p0", tmp_path / "p1"], tmp_path / "f01", chunk_size=7)
    fuse([tmp_path / "f01", tmp_path / "p2"], tmp_path / "f", chunk_size=11)  # fuse of a fusion
    fused = ReplayBuffer.load(tmp_path / "f")
    assert fused.size == sum(p.size for p in parents)
    src = np.array(fused.sources)[fused.column("source")]
    keys = Counter(zip(src, fused.column("serial"), strict=True))
    expected = Counter(
        k
        for p in parents
        for k in zip(np.array(p.sources)[p.column("source")], p.column("serial"), strict=True)
    )
    assert keys == expected and max(keys.values()) == 1  # each transition exactly once
    # rows are the parents' rows, field by field
    by_key = {(p.uuid, s): (p, i) for p in parents for i, s in enumerate(p.column("serial"))}
    cols = {
        k: fused.column(k)
        for k in (
            "obs",
            "action",
            "reward",
            "next_obs",
            "task_id",
            "terminated",
            "truncated",
            "env_id",
            "step",
        )
    }
    for j, key in enumerate(zip(src, fused.column("serial"), strict=True)):
        p, i = by_key[key]
        for k, v in cols.items():
            assert np.array_equal(v[j], p.column(k)[i]), (k, key)
    # episodes stay distinct across parents, so sequences never mix parents' episodes
    b = fused.sample(400, horizon=2)
    obs = b.obs.numpy()
    assert (obs[..., 3] == obs[0, :, 3]).all() and (np.diff(obs[..., 2], axis=0) == 1).all()
    assert (
        json.loads((tmp_path / "f" / "manifest.json").read_text())["fused_from"][1]
        == parents[2].uuid
    )
    # the fused buffer initialises a new agent's replay: new episodes are recorded as its own
    collect(fused, 5, offset=9.0)
    assert fused.sources[fused.column("source")[-1]] == fused.uuid


def test_fuse_refuses_buffers_of_different_spaces(tmp_path):
    a, b = ReplayBuffer(4, 1, 50), ReplayBuffer(4, 2, 50)
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    with pytest.raises(BufferFileError, match=r"b: fields"):
        fuse([tmp_path / "a", tmp_path / "b"], tmp_path / "f")


def _parents_for_capping(tmp_path):
    """Two saved parents: one whose ring wrapped (its oldest episode is a stored fragment), one
    that did not; small chunks so episodes run across chunk files."""
    parents = []
    for i, (cap, steps) in enumerate(((23, 60), (500, 31))):
        b = ReplayBuffer(4, 1, capacity=cap, seed=i)
        collect(b, steps, offset=float(i), task=i)
        b.flush()
        b.save(tmp_path / f"p{i}", chunk_size=5)
        parents.append(b)
    return parents


def _keys(buf):
    return list(zip(np.array(buf.sources)[buf.column("source")], buf.column("serial"),
                    strict=True))


def test_capped_fuse_keeps_a_seeded_sample_of_whole_episodes_as_stored(tmp_path):
    parents = _parents_for_capping(tmp_path)
    paths = [tmp_path / "p0", tmp_path / "p1"]
    union = sum(p.size for p in parents)
    cap = 40
    assert union > cap + 40
    fuse(paths, tmp_path / "f", chunk_size=7, capacity=cap, seed=11)
    fused = ReplayBuffer.load(tmp_path / "f", capacity=cap)
    sub = read_manifest(tmp_path / "f")["subsample"]
    assert sub["unit"] == "episode" and sub["union_transitions"] == union
    assert sub["kept_transitions"] == fused.size and sub["kept_fraction"] == fused.size / union
    # at most `cap`, short of it by less than the longest episode (the one that did not fit)
    assert cap - max(EP_LEN) < fused.size <= cap
    # the selection's episodes are the stored runs of one episode number, across chunk files
    for j, p in enumerate(parents):
        runs = buffer_mod.episode_runs(paths[j], read_manifest(paths[j]))
        ep = p.column("episode")
        expected = np.diff(np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True]))
        assert np.array_equal(runs, expected) and runs.sum() == p.size
    assert sub["union_episodes"] == sum(
        len(buffer_mod.episode_runs(q, read_manifest(q))) for q in paths)
    # every kept transition is one parent's transition, field by field as stored
    by_key = {k: (j, i) for j, p in enumerate(parents) for i, k in enumerate(_keys(p))}
    keys = _keys(fused)
    assert len(set(keys)) == len(keys)
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "task_id",
                 "env_id", "step"):
        col = fused.column(name)
        for r, k in enumerate(keys):
            j, i = by_key[k]
            assert np.array_equal(col[r], parents[j].column(name)[i]), (name, k)
    # whole episodes: each parent episode is kept entirely or not at all
    kept = set(keys)
    for j, p in enumerate(parents):
        ep = p.column("episode")
        for e in np.unique(ep):
            inside = {k in kept for k, x in zip(_keys(p), ep, strict=True) if x == e}
            assert len(inside) == 1, (j, e)
    # the episodes stay separate runs in the fused buffer: no sequence crosses an episode end
    b = fused.sample(400, horizon=3, history=2)
    obs = b.obs.numpy()
    for f in (0, 1, 3):  # env, episode of that env, parent offset
        assert (obs[..., f] == obs[0, :, f]).all()
    assert (np.diff(obs[..., 2], axis=0) == 1).all()
    # the seed decides the subset: the same seed gives the same files, another seed another
    fuse(paths, tmp_path / "g", chunk_size=7, capacity=cap, seed=11)
    fuse(paths, tmp_path / "h", chunk_size=7, capacity=cap, seed=12)
    again = ReplayBuffer.load(tmp_path / "g", capacity=cap)
    other = ReplayBuffer.load(tmp_path / "h", capacity=cap)
    assert _keys(again) == keys
    assert [c["sha256"] for c in read_manifest(tmp_path / "g")["chunks"]] == [
        c["sha256"] for c in read_manifest(tmp_path / "f")["chunks"]
    ]
    assert set(_keys(other)) != kept


def test_fuse_under_its_capacity_drops_nothing(tmp_path):
    parents = _parents_for_capping(tmp_path)
    paths = [tmp_path / "p0", tmp_path / "p1"]
    union = sum(p.size for p in parents)
    fuse(paths, tmp_path / "whole", chunk_size=7)
    fuse(paths, tmp_path / "at", chunk_size=7, capacity=union, seed=5)
    whole, at = read_manifest(tmp_path / "whole"), read_manifest(tmp_path / "at")
    assert "subsample" not in at and at["num_transitions"] == union
    assert [c["sha256"] for c in at["chunks"]] == [c["sha256"] for c in whole["chunks"]]
    # loading a union larger than the capacity asked for is refused, naming the buffer
    with pytest.raises(BufferFileError, match=r"whole: holds .* more than capacity 10"):
        ReplayBuffer.load(tmp_path / "whole", capacity=10)
    with pytest.raises(ValueError, match="capacity must be positive"):
        fuse(paths, tmp_path / "bad", capacity=0)


def test_episode_selection_fits_the_capacity_and_is_uniform():
    lengths = np.array([5, 7, 3, 5, 7, 3, 20])
    for seed in range(20):
        chosen = buffer_mod.select_episodes(lengths, 15, seed)
        assert lengths[chosen].sum() <= 15 and not chosen[6]  # too long to ever fit
    assert buffer_mod.select_episodes(lengths, 100, 0).all()
    counts = np.zeros(6)
    for seed in range(3000):  # equal lengths: each episode kept about equally often
        counts += buffer_mod.select_episodes(np.full(6, 4), 8, seed)
    assert np.allclose(counts / 3000, 2 / 6, atol=0.04)
