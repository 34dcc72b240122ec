import numpy as np, torch, torchelbow
from validate import MujocoElbow
mj = MujocoElbow(gravity=False)
plant = torchelbow.ElbowPlant(gravity=False)
rng = np.random.default_rng(0)
T, dt = 1000, 0.002
t = np.arange(T) * dt
def gen(B, cmax, exo_amp, K=3):
    U = 7
    out = np.zeros((B, T, U))
    for b in range(B):
        for u in range(U):
            f = rng.uniform(0.2, 3.0, K); ph = rng.uniform(0, 2*np.pi, K); w = rng.dirichlet(np.ones(K)) * rng.uniform(0.3, 1.0)
            s = (w[:, None] * np.sin(2*np.pi*f[:, None]*t + ph[:, None])).sum(0)
            if u == 0:
                out[b, :, u] = exo_amp * s
            else:
                c = rng.uniform(0.0, cmax)
                out[b, :, u] = c + c * s
    return out
for cmax, ea in [(0.5, 1.0), (0.3, 1.0), (0.2, 0.5), (0.1, 1.0), (0.1, 0.3), (0.05, 0.5)]:
    B = 40
    ctrl = torch.tensor(gen(B, cmax, ea))
    q0 = torch.tensor(rng.uniform(0.3, 1.97, B)); act0 = torch.tensor(ctrl[:, 0, 1:].numpy())
    st = torchelbow.PlantState(q0, torch.zeros(B, dtype=torch.float64), act0)
    r = mj.rollout(st, ctrl)
    print(cmax, ea, "in range frac", 1 - r.left_joint_range.double().mean().item(), "qdot max", r.qdot.abs().max().item())
