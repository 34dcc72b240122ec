import numpy as np, mujoco, torch, torchelbow
from torchelbow.paths import MusclePaths
model = torchelbow.load_model()
m = model.mj_model; d = mujoco.MjData(m)
def wrapped(q):
    d.qpos[0] = q; mujoco.mj_kinematics(m, d); mujoco.mj_comPos(m,d); mujoco.mj_tendon(m, d)
    out = []
    for t in range(m.ntendon):
        a, n = d.ten_wrapadr[t], d.ten_wrapnum[t]
        out.append(tuple(sorted({int(g) for g in d.wrap_obj.ravel()[a:a+n] if g >= 0})))
    return tuple(out)
qs = np.linspace(0, 2.26893, 2001)
ws = [wrapped(q) for q in qs]
sw = []
for i in range(len(qs)-1):
    if ws[i] != ws[i+1]:
        lo, hi = qs[i], qs[i+1]; wl = ws[i]
        for _ in range(60):
            mid = 0.5*(lo+hi)
            if wrapped(mid) == wl: lo = mid
            else: hi = mid
        sw.append((lo, hi, ws[i], ws[i+1]))
for s in sw: print(s)
print(ws[0], ws[-1])
paths = MusclePaths(model)
def mjLJ(q):
    d.qpos[0] = q; mujoco.mj_forward(m, d); return d.ten_length.copy(), d.ten_J.reshape(m.ntendon, -1)[:,0].copy()
Q = np.concatenate([qs] + [np.array([s[0]-e for e in (1e-3,1e-5,1e-7,1e-9, 0)]+[s[1]+e for e in (0,1e-9,1e-7,1e-5,1e-3)]) for s in sw])
L, J = paths(torch.tensor(Q))
Lm, Jm = zip(*[mjLJ(q) for q in Q]); Lm, Jm = np.array(Lm), np.array(Jm)
print("L err", np.abs(L.numpy()-Lm).max(0), "J err", np.abs(J.numpy()-Jm).max(0))
eL = np.abs(L.numpy()-Lm).max(1); i = eL.argmax(); print(Q[i], eL[i])
# jumps at switches
for s in sw:
    a, b = mjLJ(s[0]), mjLJ(s[1]); print("jump L", np.abs(a[0]-b[0]).max(), "jump J", np.abs(a[1]-b[1]).max())
print("----")
for s in sw:
    for e in (-1e-3,-1e-5,-1e-7,-1e-9,-1e-11, 0, 1e-11, 1e-9,1e-8, 1e-7,1e-6,1e-5,1e-3):
        q = (s[0] if e<=0 else s[1]) + e
        L, J = paths(torch.tensor([q], dtype=torch.float64)); Lm, Jm = mjLJ(q)
        print(s[0], e, wrapped(q), np.abs(L[0].numpy()-Lm).max(), np.abs(J[0].numpy()-Jm).max())
