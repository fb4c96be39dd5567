"""A2L / A2R probe: why the scripted policy never gets past the left subclavian (LSA).

    timeout 1800 python tools/devicesim_a2_probe.py [--steps 150] [--json docs/devicesim/a2_lsa_probe.json]

Runs each variant below on Train10-Test0 test patients 001-004 (one sub-environment each,
A2L; the baseline also A2R) for --steps steps and records, per patient, how every episode ended
(S success, F fault, T time-out, with its step) and how many steps the tip (the catheter tip for
the catheter-led variant) spent in each branch. Variants: the scripted policy as committed;
other bend targets near the LSA (towards the arch only, away from the LSA only, the vessel axis,
the inner curve, either side wall of the arch plane, continuous spin), hold-then-push aiming,
a 40 mm approach; a catheter-led run on the wire+catheter pair (wire kept 15 mm inside the
catheter, the catheter MP curve aimed); two device/geometry probes that are *not* the product:
the wire with a stEVE-like tip shape (72 deg over 15.2 mm, uniform stiffness as now) and the
LSA narrowed to 1 mm radius. Also renders the baseline tip trace for patient_002 (PNG).
Experiment code, not part of the package (devicesim README, scripted policy section).
"""
# ruff: noqa: E402, E501, E701, E702, B007, F841  (experiment code, kept as it was run)
import time

import numpy as np
import torch
import warp as wp

wp.config.quiet=True
from endonav.devicesim.env import NavConfig, dataset_env
from endonav.devicesim.scripted import ScriptedPolicy

F=torch.nn.functional
class Exp(ScriptedPolicy):
    def __init__(self, mode="aim", spin=1.0, **kw):
        super().__init__(**kw); self.mode=mode; self.spin=spin
    def _plan(self, env):
        super()._plan(env)
        # dense centreline samples per global branch
        pts=[];br=[]
        for g in env.graphs:
            for b in range(len(g.branch_length)):
                segs=np.flatnonzero(g.seg_branch==b)
                pts.append(g.p0[segs]); br.append(np.full(len(segs),len(br)))
        # br indexes not right; redo
        P=[];B=[]
        k=0
        for g in env.graphs:
            for b in range(len(g.branch_length)):
                segs=np.flatnonzero(g.seg_branch==b)
                P.append(np.vstack([g.p0[segs],g.p1[segs[-1:]]])); B.append(np.full(len(segs)+1,k)); k+=1
        self._cp=torch.as_tensor(np.vstack(P),dtype=torch.float32); self._cb=torch.as_tensor(np.concatenate(B))
    def _aim_turn(self, env, aim, avoid, has_avoid):
        if self.mode=="aim": return super()._aim_turn(env,aim,avoid,has_avoid)
        if self.mode=="spin": return torch.full((env.num_envs,),self.spin)
        x = env._pos[:, env._wire]; u = env._mat[:, env._wire]
        k = torch.searchsorted(u.contiguous(), torch.full_like(u[:, :1], 6.0)).clamp(1, u.shape[1] - 2)[:, 0]
        rows = torch.arange(x.shape[0])
        t_tip = F.normalize(x[:, 0] - x[:, 1], dim=1)
        t_shaft = F.normalize(x[rows, k] - x[rows, k + 1], dim=1)
        bend = t_tip - (t_tip * t_shaft).sum(1, keepdim=True) * t_shaft
        def lateral(w):
            return F.normalize(w - (w * t_shaft).sum(1, keepdim=True) * t_shaft, dim=1)
        if self.mode=="axis":   # bend towards the nearest centreline point of the current branch
            b=env._loc_branch.long()
            d=((self._cp[None]-x[:,0][:,None])**2).sum(-1)
            d=torch.where(self._cb[None]==b[:,None],d,1e9)
            c=self._cp[d.argmin(1)]
            want=lateral(c-x[:,0])
        elif self.mode=="away":  # only away from the sibling
            want=-lateral(avoid-x[:,0])
        elif self.mode=="toward": # only the aim point
            want=lateral(aim-x[:,0])
        ang = torch.atan2((t_shaft * torch.cross(bend, want, dim=1)).sum(1), (bend * want).sum(1))
        return (ang / (0.5 * torch.pi)).clamp(-1.0, 1.0)

def run(task, pids, pol, steps=150, devices="wire", n=None):
    n=n or len(pids)
    env=dataset_env("out/ds40","Train10-Test0","test",n,"test",0,"cpu",NavConfig(devices=devices,max_steps=steps),configurations=[{"vasculature":p,"task":task} for p in pids])
    names=[nm for g in env.graphs for nm in g.branch_names]
    obs,_=env.reset(seed=0)
    visits=[dict() for _ in range(n)]; res=[[] for _ in range(n)]
    for k in range(steps):
        a=pol(obs,env); obs,r,te,tr,info=env.step(a)
        for e in range(n):
            nm=names[int(env._loc_branch[e])]; visits[e][nm]=visits[e].get(nm,0)+1
        if bool((te|tr).any()):
            for e in np.flatnonzero((te|tr).numpy()):
                res[e].append(("S" if bool(te[e]) else ("F" if bool(info['final_info']['fault'][e]) else "T"), k))
    return visits,res
class Hold(Exp):
    """near a turn: aim first (no push while the bend is more than thr off), then push."""
    def __init__(self, target="aim", thr=20.0, hold_push=0.0, **kw):
        super().__init__(mode="x", **kw); self.target=target; self.thr=np.radians(thr); self.hold_push=hold_push
    def _plan(self, env):
        super()._plan(env)
        n_b=self._on_path.shape[0]
        inner=np.zeros((n_b,n_b,3),np.float32)
        for g,graph in enumerate(env.graphs):
            off=int(env.tables.branch_offset[g])
            for tb in range(n_b):
                pass
        # inner point for each (tb,b): chord midpoint of b's last 10 mm and the aim point
        seg_end=[]
        for g,graph in enumerate(env.graphs):
            for b in range(len(graph.branch_length)):
                seg_end.append(_point_on(graph,b,graph.branch_length[b]-10.0))
        seg_end=torch.as_tensor(np.array(seg_end),dtype=torch.float32)
        self._inner=0.5*(self._aim_point+seg_end[None,:,:])
    def _aim_turn(self, env, aim, avoid, has_avoid):
        x = env._pos[:, env._wire]; u = env._mat[:, env._wire]
        k = torch.searchsorted(u.contiguous(), torch.full_like(u[:, :1], 6.0)).clamp(1, u.shape[1] - 2)[:, 0]
        rows = torch.arange(x.shape[0])
        t_tip = F.normalize(x[:, 0] - x[:, 1], dim=1)
        t_shaft = F.normalize(x[rows, k] - x[rows, k + 1], dim=1)
        bend = t_tip - (t_tip * t_shaft).sum(1, keepdim=True) * t_shaft
        def lateral(w): return F.normalize(w - (w * t_shaft).sum(1, keepdim=True) * t_shaft, dim=1)
        tb = env._target_branch.long(); b = env._loc_branch.long()
        if self.target=="aim": want=lateral(aim-x[:,0]) - has_avoid[:,None].float()*lateral(avoid-x[:,0])
        elif self.target=="toward": want=lateral(aim-x[:,0])
        elif self.target=="inner": want=lateral(self._inner[tb,b]-x[:,0])
        elif self.target=="away": want=-lateral(avoid-x[:,0])
        ang = torch.atan2((t_shaft * torch.cross(bend, want, dim=1)).sum(1), (bend * want).sum(1))
        self._ang=ang
        return (ang / (0.5 * torch.pi)).clamp(-1.0, 1.0)
    def __call__(self, obs, env):
        self._ang=None
        a=super().__call__(obs,env)
        tb = env._target_branch.long(); b = env._loc_branch.long().clamp_min(0); s=env._loc_s
        near_turn = self._turn_at_end[tb, b] & (self._branch_length[b] - s < self.approach_mm)
        if self._ang is not None:
            hold = near_turn & (self._ang.abs()>self.thr) & (a[:,0]>0)
            a[:,0]=torch.where(hold, self.hold_push, a[:,0])
        return a
class Side(Hold):
    def __init__(self, sign=1.0, **kw):
        super().__init__(**kw); self.sign=sign
    def _plan(self, env):
        super()._plan(env)
        ends=[]
        for g,graph in enumerate(env.graphs):
            for b in range(len(graph.branch_length)):
                ends.append(_point_on(graph,b,graph.branch_length[b]))
        ends=torch.as_tensor(np.array(ends),dtype=torch.float32)
        node=ends[None].expand_as(self._aim_point)
        d_in=F.normalize(node-self._inner*0+ (node - self._inner),dim=-1)  # not used
        back=[]
        for g,graph in enumerate(env.graphs):
            for b in range(len(graph.branch_length)):
                back.append(_point_on(graph,b,graph.branch_length[b]-10.0))
        back=torch.as_tensor(np.array(back),dtype=torch.float32)[None].expand_as(self._aim_point)
        n=torch.cross(node-back, self._aim_point-node, dim=-1)
        self._side=F.normalize(n,dim=-1)*self.sign
    def _aim_turn(self, env, aim, avoid, has_avoid):
        if self.target!="side": return super()._aim_turn(env,aim,avoid,has_avoid)
        x = env._pos[:, env._wire]; u = env._mat[:, env._wire]
        k = torch.searchsorted(u.contiguous(), torch.full_like(u[:, :1], 6.0)).clamp(1, u.shape[1] - 2)[:, 0]
        rows = torch.arange(x.shape[0])
        t_tip = F.normalize(x[:, 0] - x[:, 1], dim=1)
        t_shaft = F.normalize(x[rows, k] - x[rows, k + 1], dim=1)
        bend = t_tip - (t_tip * t_shaft).sum(1, keepdim=True) * t_shaft
        tb = env._target_branch.long(); b = env._loc_branch.long()
        w=self._side[tb,b]; want=F.normalize(w - (w * t_shaft).sum(1, keepdim=True) * t_shaft, dim=1)
        ang = torch.atan2((t_shaft * torch.cross(bend, want, dim=1)).sum(1), (bend * want).sum(1))
        self._ang=ang
        return (ang / (0.5 * torch.pi)).clamp(-1.0, 1.0)
class Cath(Hold):
    """catheter-led: wire pulled inside the catheter, catheter pushed and aimed."""
    def __init__(self, target="toward", cpush=0.3, retract_wire=8, **kw):
        super().__init__(target=target, **kw); self.cpush=cpush; self.rw=retract_wire
    def __call__(self, obs, env):
        if self._plan_env is not env: self._plan(env)
        n=env.num_envs
        o=env.model.vertex_offsets[1]; nc=env.specs[1].n_vertices
        xc=env._pos[:,o:o+nc]; uc=env._mat[:,o:o+nc]
        # locate the catheter tip on the host
        bs=[];ss=[]
        for e in range(n):
            v=int(env._env_vasc[e]); g=env.graphs[v]
            b,s,_=g.locate(xc[e,0].numpy()[None]); bs.append(int(b[0])+int(env.tables.branch_offset[v])); ss.append(float(s[0]))
        b=torch.tensor(bs); s=torch.tensor(ss,dtype=torch.float32)
        tb=env._target_branch.long()
        on=self._on_path[tb,b]; wrong=~on
        near=self._turn_at_end[tb,b] & (self._branch_length[b]-s < self.approach_mm)
        # aim the catheter's bend
        k = torch.searchsorted(uc.contiguous(), torch.full_like(uc[:, :1], 30.0)).clamp(1, nc-2)[:, 0]
        rows=torch.arange(n)
        t_tip=F.normalize(xc[:,0]-xc[:,1],dim=1); t_sh=F.normalize(xc[rows,k]-xc[rows,k+1],dim=1)
        bend=t_tip-(t_tip*t_sh).sum(1,keepdim=True)*t_sh
        def lateral(w): return F.normalize(w-(w*t_sh).sum(1,keepdim=True)*t_sh,dim=1)
        aim=self._aim_point[tb,b]; avoid=self._avoid_point[tb,b]
        if self.target=="inner": want=lateral(self._inner[tb,b]-xc[:,0])
        else: want=lateral(aim-xc[:,0])
        ang=torch.atan2((t_sh*torch.cross(bend,want,dim=1)).sum(1),(bend*want).sum(1))
        rot=(ang/(0.5*torch.pi)).clamp(-1,1)
        gap=env._ins[:,0]-env._ins[:,1]   # wire tip ahead of catheter tip (mm)
        a=torch.zeros(n,4)
        ct=torch.where(wrong, -0.4, torch.where(near, torch.where(ang.abs()<self.thr, self.cpush, 0.0), self.cpush))
        early=env._steps<self.rw
        ct=torch.where(early,0.0,ct)
        a[:,2]=ct; a[:,3]=torch.where(near|wrong, rot, 0.0)
        # wire: keep its tip 15 mm inside the catheter
        a[:,0]=((-15.0-gap)/5.3).clamp(-1,1)*0.5 + ct
        self.cb=b
        return a
def runc(task,pids,pol,steps):
    n=len(pids)
    env=dataset_env("out/ds40","Train10-Test0","test",n,"test",0,"cpu",NavConfig(devices="wire+catheter",max_steps=steps),configurations=[{"vasculature":p,"task":task} for p in pids])
    names=[nm for g in env.graphs for nm in g.branch_names]
    obs,_=env.reset(seed=0); visits=[dict() for _ in range(n)]; res=[[] for _ in range(n)]
    for k in range(steps):
        a=pol(obs,env); obs,r,te,tr,info=env.step(a)
        for e in range(n):
            nm=names[int(pol.cb[e])]; visits[e][nm]=visits[e].get(nm,0)+1
        if bool((te|tr).any()):
            for e in np.flatnonzero((te|tr).numpy()):
                res[e].append(("S" if bool(te[e]) else ("F" if bool(info['final_info']['fault'][e]) else "T"), k))
    return visits,res


# ------------------------------------------------------------------ probes of the device / tree
import dataclasses  # noqa: E402
import json  # noqa: E402

import endonav.devicesim.env as E  # noqa: E402
from endonav.devicesim.devices import GUIDEWIRE_0035, TipArc  # noqa: E402
from endonav.devicesim.env import NavVecEnv  # noqa: E402
from endonav.devicesim.scripted import _point_on  # noqa: E402,F401
from endonav.devicesim.tasks import NavPatient, load_patients  # noqa: E402
from endonav.vessel_builder.dataset import Dataset  # noqa: E402

PIDS = ["patient_001", "patient_002", "patient_003", "patient_004"]


def run_with_tip(arcs, task, pids, pol, steps):
    E.GUIDEWIRE_0035 = dataclasses.replace(GUIDEWIRE_0035, tip_arcs=arcs)
    try:
        return run(task, pids, pol, steps, "wire")
    finally:
        E.GUIDEWIRE_0035 = GUIDEWIRE_0035


def run_narrow_lsa(radius, task, pids, pol, steps):
    pats = load_patients(Dataset.open("out/ds40"), pids, 0)
    new = []
    for p in pats:
        br = tuple(dataclasses.replace(b, radii=np.minimum(b.radii, radius)) if b.name == "LSA"
                   else b for b in p.tree.branches)
        t2 = dataclasses.replace(p.tree, branches=br)
        new.append(NavPatient(p.id, t2, p.regions, p.augmentations, (t2,)))
    env = NavVecEnv(new, len(new), "test", 0, None, [{"vasculature": q, "task": task} for q in pids],
                    "cpu", NavConfig(devices="wire", max_steps=steps))
    names = [nm for g in env.graphs for nm in g.branch_names]
    obs, _ = env.reset(seed=0)
    n = len(new)
    visits = [dict() for _ in range(n)]
    res = [[] for _ in range(n)]
    for k in range(steps):
        a = pol(obs, env)
        obs, r, te, tr, info = env.step(a)
        for e in range(n):
            nm = names[int(env._loc_branch[e])]
            visits[e][nm] = visits[e].get(nm, 0) + 1
        if bool((te | tr).any()):
            for e in np.flatnonzero((te | tr).numpy()):
                res[e].append(("S" if bool(te[e]) else
                               ("F" if bool(info["final_info"]["fault"][e]) else "T"), k))
    return visits, res


def render_trace(path, steps=60, pid="patient_002"):
    """The committed scripted policy on one A2L episode: tip trace and wire shapes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    env = dataset_env("out/ds40", "Train10-Test0", "test", 1, "test", 0, "cpu",
                      NavConfig(devices="wire", max_steps=steps),
                      configurations=[{"vasculature": pid, "task": "A2L"}])
    names = [nm for g in env.graphs for nm in g.branch_names]
    pol = ScriptedPolicy()
    obs, _ = env.reset(seed=0)
    rec = []
    for k in range(steps):
        a = pol(obs, env)
        rec.append((k, names[int(env._loc_branch[0])], float(env._loc_s[0]),
                    env.devices_now(0)[0].copy()))
        obs, r, te, tr, info = env.step(a)
        if bool(te[0] | tr[0]):
            break
    tree = env.tree_of(0)
    target = env._target_point[0].numpy()
    tips = np.array([x[3][0] for x in rec])
    shown = [0, 3, 5, 6, 17, 18]
    keep = {"aorta_descending", "aorta_arch_1", "aorta_arch_2", "aorta_ascending", "BCT", "LCCA",
            "LSA", "RCCA", "RSA", "aorta_thoracic"}
    arch = np.vstack([tree.branch(n).points for n in ("aorta_arch_1", "aorta_ascending")])
    h = arch[:, :2] - arch[:, :2].mean(0)
    e_u = np.linalg.svd(h, full_matrices=False)[2][0]  # the arch's horizontal span
    e_u = np.array([e_u[0], e_u[1], 0.0]) * (1 if e_u[0] < 0 else -1)  # ascending on the left
    basis = {"AP: patient left -> right of image, superior up": (np.array([1.0, 0, 0]),
                                                                 np.array([0, 0, 1.0])),
             "arch plane (LAO-like): ascending left, descending right": (-e_u,
                                                                         np.array([0, 0, 1.0]))}
    fig, axs = plt.subplots(1, 2, figsize=(13, 7))
    cols = plt.cm.plasma(np.linspace(0, 0.85, len(shown)))
    for ax, (title, (bu, bv)) in zip(axs, basis.items(), strict=True):
        def uv(p, bu=bu, bv=bv):
            p = np.atleast_2d(p)
            return p @ bu, p @ bv

        for b in tree.branches:
            if b.name not in keep:
                continue
            pu, pv = uv(b.points)
            for a_, b_, r in zip(pu, pv, b.radii, strict=True):
                ax.add_patch(Circle((a_, b_), r, color="0.88", zorder=0))
            ax.plot(pu, pv, "-", color="0.6", lw=0.7)
            m = min(len(pu) - 1, len(pu) // 3)
            ax.text(pu[m], pv[m], b.name, fontsize=8, color="0.25", clip_on=True)
        tu, tv = uv(tips)
        ax.plot(tu, tv, ".", ms=3, color="tab:red", alpha=0.5, label="tip, every step")
        for c, k in zip(cols, shown, strict=True):
            if k < len(rec):
                wu, wv = uv(rec[k][3][:40])
                ax.plot(wu, wv, "-", color=c, lw=1.6,
                        label=f"step {k}: tip in {rec[k][1]} s={rec[k][2]:.0f} mm")
        gu, gv = uv(target)
        ax.plot(gu, gv, "*", color="orange", ms=15, label="A2L target (LCCA)")
        cu, cv = uv(tips.mean(0))
        ax.set_xlim(cu[0] - 60, cu[0] + 40)
        ax.set_ylim(cv[0] - 45, cv[0] + 75)
        ax.set_aspect("equal")
        ax.set_title(title)
    axs[1].legend(fontsize=7, loc="upper right", bbox_to_anchor=(1.0, 1.0), framealpha=0.9)
    fig.suptitle(f"{pid} A2L, scripted policy (wire): up the descending aorta, into the LSA "
                 "mouth, back, again", fontsize=10)
    fig.subplots_adjust(left=0.05, right=0.98, top=0.9, bottom=0.06, wspace=0.15)
    plt.savefig(path, dpi=80)
    return [(k, b, round(s, 1)) for k, b, s, _ in rec]


VARIANTS = {
    "baseline scripted (committed)": lambda: ("wire", ScriptedPolicy()),
    "bend towards the arch only": lambda: ("wire", Hold("toward")),
    "bend away from the LSA only": lambda: ("wire", Exp("away")),
    "bend to the vessel axis": lambda: ("wire", Exp("axis")),
    "hold still until aimed (scripted aim)": lambda: ("wire", Hold("aim")),
    "hold + inner curve, 40 mm approach": lambda: ("wire", Hold("inner", approach_mm=40)),
    "hold + side wall +n, 40 mm approach": lambda: ("wire", Side(1.0, target="side", approach_mm=40)),
    "hold + side wall -n, 40 mm approach": lambda: ("wire", Side(-1.0, target="side", approach_mm=40)),
    "continuous spin, 40 mm approach": lambda: ("wire", Exp("spin", approach_mm=40)),
    "catheter-led pair, MP curve aimed at the arch": lambda: ("cath", Cath("toward", approach_mm=40)),
    "catheter-led pair, MP curve to the inner curve, slow": lambda: (
        "cath", Cath("inner", approach_mm=40, cpush=0.15)),
    "PROBE wire tip 72 deg over 15.2 mm (stEVE shape), hold + inner": lambda: (
        "tip", Hold("inner", approach_mm=40)),
    "PROBE wire tip 72 deg over 15.2 mm (stEVE shape), spin": lambda: ("tip", Exp("spin")),
    "PROBE LSA narrowed to 1 mm radius, baseline scripted": lambda: ("narrow", ScriptedPolicy()),
}


def main():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--json", default="docs/devicesim/a2_lsa_probe.json")
    ap.add_argument("--png", default="docs/devicesim/a2_lsa_capture.png")
    ap.add_argument("--only", default=None, help="substring of the variant names to run")
    args = ap.parse_args()
    out = {"patients": PIDS, "steps": args.steps, "split": "Train10-Test0 test, out/ds40",
           "legend": "per patient: episode ends (S success / F fault / T time-out, step) and "
                     "steps per branch of the (leading) tip", "runs": {}}
    trace = render_trace(args.png)
    out["trace_patient_002"] = trace
    for name, make in VARIANTS.items():
        if args.only and args.only not in name:
            continue
        for task in (["A2L", "A2R"] if name.startswith("baseline") else ["A2L"]):
            kind, pol = make()
            t0 = time.time()
            if kind == "wire":
                v, r = run(task, PIDS, pol, args.steps, "wire")
            elif kind == "cath":
                v, r = runc(task, PIDS, pol, args.steps)
            elif kind == "tip":
                v, r = run_with_tip((TipArc(0.0, 15.2, 72.0),), task, PIDS, pol, args.steps)
            else:
                v, r = run_narrow_lsa(1.0, task, PIDS, pol, args.steps)
            key = f"{task}: {name}"
            out["runs"][key] = {p: {"ends": r[e], "branch_steps": v[e]}
                                for e, p in enumerate(PIDS)}
            past = sum(sum(n for b, n in v[e].items()
                           if b not in ("aorta_descending", "LSA", "aorta_thoracic"))
                       for e in range(len(PIDS)))
            print(f"{key:75s} steps past the LSA junction: {past:4d}  "
                  f"successes: {sum(x[0] == 'S' for rr in r for x in rr)}  "
                  f"faults: {sum(x[0] == 'F' for rr in r for x in rr)}  ({time.time() - t0:.0f} s)",
                  flush=True)
    with open(args.json, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
