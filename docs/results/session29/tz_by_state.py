"""Per-case Tz MSE of the paper protocol against the sample's initial state: the data itself
(paper-data) and the shipped model's unconditional DDIM draws, same seeds."""
import json, sys
import numpy as np
from trajdiffuser.diffusion import TrajDiffuser
from trajdiffuser.evaluate.paper import _data_cases, problem_from_sample, WIDEST_BOUNDS
from trajdiffuser.layout import Trajectory
from trajdiffuser.optimizer import solve
from trajdiffuser.threads import limited

rows = []
model = TrajDiffuser.load()
with limited():
    for seed in map(int, sys.argv[1:]):
        data, _ = _data_cases(50, seed)
        s = model.sample(None, n=50, seed=seed)
        for kind, cases in (("data", data), ("model", [(None, z, t) for z, t in zip(s.z, s.t_f)])):
            for _, z, t_f in cases:
                if not (np.all(np.isfinite(z)) and t_f > 0 and z[13, 0] > WIDEST_BOUNDS["m_dry"]):
                    continue
                try:
                    p = problem_from_sample(z)
                except Exception:
                    continue
                r = solve(p, warm_start=Trajectory(z, float(t_f)))
                if not r.converged:
                    continue
                rows.append({"kind": kind, "seed": seed, "tz": float(((z[14] - r.trajectory.z[14]) ** 2).mean()),
                             "r_up0": float(z[0, 0]), "r_norm0": float(np.linalg.norm(z[0:3, 0])),
                             "v_norm0": float(np.linalg.norm(z[3:6, 0])), "m0": float(z[13, 0]),
                             "t_f": float(t_f), "t_f_opt": float(r.t_f),
                             "thrust": float(np.linalg.norm(z[14:17], axis=0).mean())})
json.dump(rows, open("tz_by_state.json", "w"))  # in the working folder
for kind in ("data", "model"):
    k = [r for r in rows if r["kind"] == kind]
    print(kind, len(k), "Tz", round(np.mean([r["tz"] for r in k]), 2),
          "r_up0 mean/std", round(np.mean([r["r_up0"] for r in k]), 2), round(np.std([r["r_up0"] for r in k]), 2),
          "t_f_opt", round(np.mean([r["t_f_opt"] for r in k]), 2), "thrust", round(np.mean([r["thrust"] for r in k]), 2))
# what the data's own Tz predicts at the model's cases: a linear fit on the data's features
d, m = ([r for r in rows if r["kind"] == kind] for kind in ("data", "model"))
feat = lambda r: [1, r["r_up0"], r["r_norm0"], r["v_norm0"], r["m0"], r["thrust"], r["t_f"] / r["t_f_opt"]]
beta, *_ = np.linalg.lstsq(np.array([feat(r) for r in d]), np.array([r["tz"] for r in d]), rcond=None)
print("the data's fit at the model's cases", round(float(np.mean(np.array([feat(r) for r in m]) @ beta)), 2))
