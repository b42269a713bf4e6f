#!/usr/bin/env python3
"""Independent reference values for the control crate's golden tests (scipy + quadprog).

Run from the repository root after a model change:
    UPDATE_GOLDEN=1 cargo test -p control --test golden   # writes qp_instance.json
    python3 control/tests/golden/make_golden.py           # writes scipy_golden.json
    cargo test -p control --test golden                   # compares
Needs: pip install numpy scipy quadprog. The Rust tests themselves need no Python.
"""
import json
import pathlib
import subprocess

import numpy as np
import quadprog
import scipy
import scipy.linalg as la

HERE = pathlib.Path(__file__).resolve().parent
TS = 0.01

doc = json.loads(subprocess.check_output(
    ["cargo", "run", "-q", "--release", "--", "models", "--mode", "hover", "--format", "json"],
    cwd=HERE.parents[2]))
A = np.array(doc["A"])
B = np.array(doc["B"])
veh = doc["vehicle"]
n, m = B.shape

# Disturbances: forces [N] into the velocity rows by 1/m, torques [N m] into the rate rows by J^-1.
Bd_c = np.zeros((n, 6))
Bd_c[3:6, 0:3] = np.eye(3) / veh["mass_kg"]
Bd_c[9:12, 3:6] = np.diag([1 / veh["ixx_kg_m2"], 1 / veh["iyy_kg_m2"], 1 / veh["izz_kg_m2"]])
Bc = np.hstack([B, Bd_c])
M = np.zeros((n + Bc.shape[1], n + Bc.shape[1]))
M[:n, :n] = A * TS
M[:n, n:] = Bc * TS
E = la.expm(M)
Ad, Bd_all = E[:n, :n], E[:n, n:]
Bd, Bdd = Bd_all[:, :m], Bd_all[:, m:]

# LQR DARE on the full hover model.
Q = np.diag([1, 1, 2, 0.5, 0.5, 0.5, 100, 100, 50, 1, 1, 0.5])
R = np.diag([20.0, 5.0, 5.0, 5.0])
X = la.solve_discrete_are(Ad, Bd, Q, R)
K = np.linalg.solve(R + Bd.T @ X @ Bd, Bd.T @ X @ Ad)

# Kalman on the disturbance-augmented model, all states measured.
nd = 6
Aa = np.block([[Ad, Bdd], [np.zeros((nd, n)), np.eye(nd)]])
Ca = np.hstack([np.eye(n), np.zeros((n, nd))])
w_x = [1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-4] * 3
mass, ixx, iyy, izz = veh["mass_kg"], veh["ixx_kg_m2"], veh["iyy_kg_m2"], veh["izz_kg_m2"]
w_d = [(mass * 0.02) ** 2] * 3 + [(ixx * 0.01) ** 2, (iyy * 0.01) ** 2, (izz * 0.01) ** 2]
W = np.diag(w_x + w_d)
deg = np.pi / 180
V = np.diag([0.02 ** 2] * 3 + [0.05 ** 2] * 3 + [(0.2 * deg) ** 2] * 3 + [(0.5 * deg) ** 2] * 3)
P = la.solve_discrete_are(Aa.T, Ca.T, W, V)
Mgain = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + V)

out = {
    "generator": f"scipy {scipy.__version__}, numpy {np.__version__}, quadprog",
    "ts_s": TS,
    "Ad": Ad.tolist(), "Bd": Bd.tolist(), "Bdd": Bdd.tolist(),
    "lqr_Q": np.diag(Q).tolist(), "lqr_R": np.diag(R).tolist(),
    "lqr_X": X.tolist(), "lqr_K": K.tolist(),
    "kf_W": np.diag(W).tolist(), "kf_V": np.diag(V).tolist(),
    "kf_P": P.tolist(), "kf_M": Mgain.tolist(),
}

# The MPC QP instance written by the Rust test: min 1/2 U'PU + q'U  s.t.  A U <= b.
inst_path = HERE / "qp_instance.json"
if inst_path.exists():
    inst = json.loads(inst_path.read_text())
    Pq = np.array(inst["P"])
    q = np.array(inst["q"])
    Ac = np.array(inst["A"])
    b = np.array(inst["b"])
    # quadprog: min 1/2 x'Gx - a'x  s.t.  C'x >= b0
    x, f, *_ = quadprog.solve_qp(Pq, -q, -Ac.T, -b)
    out["qp_objective"] = float(f)
    out["qp_x"] = x.tolist()

(HERE / "scipy_golden.json").write_text(json.dumps(out, indent=1) + "\n")
print("wrote", HERE / "scipy_golden.json")
