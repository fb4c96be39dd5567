"""Shipped controllers (export, load, errors) and the demo that evaluates one in the simulator."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

from endonav.agents.checkpoint import save_state
from endonav.agents.config import TDMPC2Config
from endonav.agents.tdmpc2 import TDMPC2
from endonav.pef import showcase
from endonav.pef.controller import (
    ControllerError,
    _sha256,
    export_controller,
    load_controller,
    write_controller,
)
from endonav.vessel_builder.dataset import build_dataset, patient_seeds

OBS, ACT = 18, 4


def small_cfg(**kw) -> TDMPC2Config:
    base = dict(enc_dim=32, mlp_dim=48, latent_dim=32, num_q=2, num_bins=21, lstm_dim=8,
                episodic=True, num_tasks=5, task_dim=8, num_samples=32, iterations=2,
                num_elites=4, num_pi_trajs=4, amp="bf16")
    return TDMPC2Config(**{**base, **kw})


def trained_like(tmp_path, cfg=None, tasks=("A1", "A2L", "A2R", "A3L", "A3R")):
    """A TD-MPC2 agent saved as tools/train_nav.py saves its best/ folder (with curve.json)."""
    torch.manual_seed(0)
    agent = TDMPC2(cfg or small_cfg(), OBS, ACT, 200, "cpu")
    with torch.no_grad():  # non-zero heads, so actions depend on every module
        for p in agent.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    run = tmp_path / "run"
    save_state(run / "best", {"algo": "tdmpc2", "config": dataclasses.asdict(agent.cfg),
                              "agent": agent.state_dict(),
                              "extra": {"env_steps": 1234, "sr": 40.0}})
    (run / "curve.json").write_text(json.dumps({
        "task": list(tasks), "devices": "wire+catheter", "split": "Train10-Test0", "seed": 0,
        "num_envs": 8, "card": "test card",
        "curve": [{"env_steps": 1234, "sr": 40.0, "pt": 9.0, "pr": 50.0}]}))
    return agent, run


def rounded(agent: TDMPC2, dtype=torch.float16) -> TDMPC2:
    """The agent with its weights rounded to `dtype` and back, float32 acting (amp off)."""
    twin = TDMPC2(agent.cfg.replace(amp="off"), OBS, ACT, 200, "cpu")
    twin.model.load_state_dict({k: v.to(dtype).float() for k, v in
                                agent.model.state_dict().items()})
    twin.model.eval()
    return twin


def fixed_obs(n=6, seed=3):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, OBS, generator=g), torch.tensor([0, 1, 2, 3, 4, 0])[:n]


def act(agent, obs, task, steps=3, seed=11):
    torch.manual_seed(seed)
    state = agent.new_acting_state(len(obs))
    out = []
    for k in range(steps):
        first = torch.full((len(obs),), k == 0)
        out.append(agent.act(obs + 0.1 * k, first, state, task=task, eval_mode=True))
    return torch.stack(out)


# --------------------------------------------------------------------------- export / load
def test_export_then_load_acts_as_the_trained_agent(tmp_path):
    agent, run = trained_like(tmp_path)
    weights, meta_path = export_controller(run / "best", tmp_path / "ctl" / "nav",
                                           command="python tools/train_nav.py ...")
    meta = json.loads(meta_path.read_text())
    assert (meta["obs_dim"], meta["act_dim"], meta["devices"]) == (OBS, ACT, "wire+catheter")
    assert meta["training"]["env_steps"] == 1234 and meta["training"]["card"] == "test card"
    assert meta["training"]["eval"]["pt"] == 9.0
    assert meta["training"]["command"] == "python tools/train_nav.py ..."
    tensors = load_file(str(weights))
    assert not any(k.startswith("_target_Qs") for k in tensors)
    assert {v.dtype for v in tensors.values()} == {torch.float16}
    n_acting = sum(v.numel() for k, v in agent.model.state_dict().items()
                   if not k.startswith("_target_Qs"))
    assert meta["weights"]["parameters"] == n_acting
    assert weights.stat().st_size < 2 * n_acting + 20_000  # two bytes a weight, small header

    obs, task = fixed_obs()
    twin = rounded(agent)
    for planner in ({"mpc": False}, {"mpc": True}):
        ctl = load_controller(meta_path, **planner)
        assert ctl.agent.cfg.amp == "off" and ctl.agent.cfg.mpc == planner["mpc"]
        assert ctl.agent.model._pi[0].weight.dtype == torch.float32
        twin.cfg = twin.cfg.replace(**planner)
        # the loaded agent is the trained one with 16-bit weights, action for action ...
        assert torch.equal(act(ctl.agent, obs, task), act(twin, obs, task))
    # ... and the policy prior's actions stay within 16-bit rounding of the original's
    ref = copy.copy(agent)
    ref.cfg = agent.cfg.replace(mpc=False, amp="off")
    ctl = load_controller(weights, mpc=False)  # either file names the controller
    diff = (act(ctl.agent, obs, task) - act(ref, obs, task)).abs().max()
    assert 0 < diff < 2e-2


def test_policy_only_export_is_smaller_and_refuses_mppi(tmp_path):
    agent, run = trained_like(tmp_path)
    full, _ = export_controller(run / "best", tmp_path / "full")
    small, meta = export_controller(run / "best", tmp_path / "prior", policy_only=True,
                                    dtype="bfloat16")
    assert small.stat().st_size < 0.5 * full.stat().st_size
    assert not any(k.startswith(("_Qs", "_dynamics", "_reward", "_termination"))
                   for k in load_file(str(small)))
    obs, task = fixed_obs()
    a = act(load_controller(meta, mpc=False).agent, obs, task)
    b = act(_prior(rounded(agent, torch.bfloat16)), obs, task)
    assert torch.equal(a, b)
    with pytest.raises(ControllerError, match="policy-only"):
        load_controller(meta)


def _prior(agent):
    agent.cfg = agent.cfg.replace(mpc=False)
    return agent


def test_export_needs_a_tdmpc2_state_and_its_tasks(tmp_path):
    with pytest.raises(ControllerError, match="missing state.json"):
        export_controller(tmp_path / "nothing", tmp_path / "out")
    save_state(tmp_path / "sac", {"algo": "sac", "config": {}, "agent": {}})
    with pytest.raises(ControllerError, match="only TD-MPC2"):
        export_controller(tmp_path / "sac", tmp_path / "out")
    agent, run = trained_like(tmp_path)
    (run / "curve.json").unlink()
    with pytest.raises(ControllerError, match="pass tasks"):
        export_controller(run / "best", tmp_path / "out")
    _, meta = export_controller(run / "best", tmp_path / "out", tasks=["A1"])
    assert json.loads(meta.read_text())["tasks"] == ["A1"]


@pytest.fixture
def exported(tmp_path):
    agent, run = trained_like(tmp_path)
    return export_controller(run / "best", tmp_path / "ctl" / "nav")


def test_missing_files_name_the_file(exported):
    weights, meta = exported
    weights.unlink()
    with pytest.raises(ControllerError, match=r"nav\.safetensors: missing"):
        load_controller(meta)
    meta.unlink()
    with pytest.raises(ControllerError, match=r"nav\.json: no such controller"):
        load_controller(weights)


def test_malformed_description_names_the_problem(exported):
    _, meta = exported
    doc = json.loads(meta.read_text())
    meta.write_text("{not json")
    with pytest.raises(ControllerError, match=r"nav\.json: not valid JSON"):
        load_controller(meta)
    meta.write_text(json.dumps({**doc, "format": "something-else"}))
    with pytest.raises(ControllerError, match="format is 'something-else'"):
        load_controller(meta)
    meta.write_text(json.dumps({k: v for k, v in doc.items() if k != "obs_dim"}))
    with pytest.raises(ControllerError, match=r"missing \['obs_dim'\]"):
        load_controller(meta)
    meta.write_text(json.dumps({**doc, "config": {**doc["config"], "wings": 2}}))
    with pytest.raises(ControllerError, match=r"does not know: \['wings'\]"):
        load_controller(meta)


def test_changed_or_mismatched_weights_are_refused(exported):
    weights, meta = exported
    tensors = load_file(str(weights))
    raw = bytearray(weights.read_bytes())
    raw[-1] ^= 0xFF
    weights.write_bytes(bytes(raw))
    with pytest.raises(ControllerError, match="SHA-256 does not match"):
        load_controller(meta)
    # a tensor short (checksum updated): the error names it
    save_file({k: v for k, v in tensors.items() if k != "_pi.0.weight"}, str(weights))
    _fix_sha(weights, meta)
    with pytest.raises(ControllerError, match=r"missing \['_pi\.0\.weight'\]"):
        load_controller(meta)
    narrow = tensors["_pi.0.weight"][:, :3].contiguous()
    save_file({**tensors, "_pi.0.weight": narrow}, str(weights))
    _fix_sha(weights, meta)
    with pytest.raises(ControllerError, match=r"'_pi\.0\.weight' has shape"):
        load_controller(meta)
    weights.write_bytes(b"not a safetensors file")
    _fix_sha(weights, meta)
    with pytest.raises(ControllerError, match="unreadable safetensors"):
        load_controller(meta)


def _fix_sha(weights, meta):
    doc = json.loads(meta.read_text())
    doc["weights"]["sha256"] = _sha256(weights)
    meta.write_text(json.dumps(doc))


# ------------------------------------------------------------------------------------ demo
def test_demo_without_a_controller_says_which_file(tmp_path, capsys):
    missing = tmp_path / "controllers" / "absent.json"
    assert showcase.main(["--out", str(tmp_path / "out"), "--controller", str(missing)]) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert "no trained controller at" in text and "absent.json" in text
    assert not (tmp_path / "out").exists()


def test_default_training_patients_are_train10_of_the_40_patient_dataset():
    info, specs = showcase.training_patients({})
    assert (info["seed"], info["patients"], info["split"]) == (0, 40, "Train10-Test0")
    seeds = patient_seeds(0, 40)
    assert [s.id for s in specs] == ["patient_001", "patient_002", "patient_003", "patient_004",
                                     "patient_011", "patient_018", "patient_023", "patient_024",
                                     "patient_027", "patient_034"]
    assert all(s.seed == seeds[s.index] and s.sha256 is None for s in specs)


@pytest.fixture(scope="module")
def two_patients(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    build_dataset(root / "full", patients=2, seed=0, workers=2)
    return root


def test_demo_patients_are_the_training_files(two_patients, tmp_path):
    from endonav.pef.controller import dataset_provenance

    prov = dataset_provenance(two_patients / "full")
    info, specs = showcase.training_patients({"dataset": prov})
    assert len(specs) == 1 and specs[0].sha256 == prov["train"][0]["sha256"]
    manifest = showcase.build_patients(tmp_path / "sub", info, specs)
    row = manifest["patients"][0]
    assert row["id"] == specs[0].id and row["matches"] is True
    assert manifest["splits"] == prov["splits"]
    before = (tmp_path / "sub" / row["file"]).stat().st_mtime_ns
    again = showcase.build_patients(tmp_path / "sub", info, specs)  # reused, not rebuilt
    assert (tmp_path / "sub" / row["file"]).stat().st_mtime_ns == before
    assert again["patients"][0]["matches"] is True
    wrong = [dataclasses.replace(specs[0], sha256="0" * 64)]
    assert showcase.build_patients(tmp_path / "sub", info, wrong)["patients"][0]["matches"] \
        is False


def test_demo_end_to_end_on_the_simulator(two_patients, tmp_path):
    from endonav.pef.controller import dataset_provenance

    torch.manual_seed(0)
    agent = TDMPC2(small_cfg(num_tasks=1), OBS, ACT, 200, "cpu")
    write_controller(tmp_path / "ctl", agent.cfg, agent.model.state_dict(), OBS, ACT,
                     ["A1", "A3L"], devices="wire+catheter",
                     dataset=dataset_provenance(two_patients / "full"))
    out = tmp_path / "demo"
    res = showcase.run(out, tmp_path / "ctl.json", patients=1, max_steps=3)
    assert [e["task"] for e in res["episodes"]] == ["A1", "A3L"]
    assert all(e["steps"] == 3 and not e["success"] for e in res["episodes"])  # time limit
    assert set(res["metrics"]) == {"A1", "A3L", "all"}
    assert res["metrics"]["all"]["episodes"] == 2 and res["metrics"]["all"]["sr"] == 0.0
    assert res["patients"][0]["matches"] is True
    assert json.loads((out / "showcase.json").read_text())["metrics"] == res["metrics"]
    gif = Image.open(out / "episode.gif")
    assert gif.n_frames == 3  # the states before steps 1, 2 and 3
    png = np.asarray(Image.open(out / "episode.png").convert("RGB"))
    assert gif.size == (png.shape[1], png.shape[0])
    orange = np.all(np.abs(png.astype(int) - (255, 127, 14)) < 8, axis=-1)
    assert orange.sum() > 20  # the target ring
    dark = np.all(png < 10, axis=-1)[50:-30]  # below the title, above the footer
    assert dark.sum() > 50  # the guidewire
