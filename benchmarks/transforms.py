# Perception-transform timings on CUDA (4096 envs x 1000 points): `python benchmarks/transforms.py`.
# Also checks whether torch.linalg.eigh synchronises (the reason for siglona's own eigensolver).
import time, torch
from tensordict import TensorDict
from siglona.transforms import (BlindSpotDrift, HistoryStack, KFUpsample, LowRateMeasurement, SigmaPointNoise,
                                SigmaPointTransform)
from siglona.transforms.geometry import symmetric_eig3
dev = "cuda"
# 1) does torch.linalg.eigh sync on CUDA?
A = torch.randn(4096, 3, 3, device=dev); A = A @ A.transpose(-1, -2)
torch.cuda.synchronize(); torch.cuda.set_sync_debug_mode("error")
try:
    torch.linalg.eigh(A); print("eigh: no sync")
except RuntimeError as e:
    print("eigh syncs:", str(e)[:80])
torch.cuda.set_sync_debug_mode(0)
def tm(f, n=50):
    f(); torch.cuda.synchronize(); t = time.perf_counter()
    for _ in range(n): f()
    torch.cuda.synchronize(); return (time.perf_counter() - t) / n * 1e3
base = tm(lambda: torch.linalg.eigh(A))
print("| eigensolver (4096 x 3x3) | ms | x eigh |\n|---|---|---|")
for name, f in [("torch.linalg.eigh (syncs)", lambda: torch.linalg.eigh(A)),
                ("symmetric_eig3 closed_form", lambda: symmetric_eig3(A)),
                ("symmetric_eig3 jacobi", lambda: symmetric_eig3(A, method="jacobi"))]:
    ms = tm(f); print(f"| {name} | {ms:.3f} | {ms / base:.2f} |")
B, N = 4096, 1000
n = torch.nn.functional.normalize(torch.randn(B, N, 3, device=dev), dim=-1)
pts = 0.05 * n + torch.tensor([0.0, 0.1, 1.0], device=dev)
T = torch.eye(4, device=dev).expand(B, 4, 4).clone()
td = TensorDict({"points_c": pts, "normals_c": n, "T_world_cam": T}, [B], device=dev)
chains = {
    "sigma": [SigmaPointTransform()],
    "train": [SigmaPointTransform(), SigmaPointNoise(), BlindSpotDrift(), HistoryStack()],
    "eval_kf": [SigmaPointTransform(), LowRateMeasurement(), KFUpsample(max_delay=10), HistoryStack()],
}
for name, ch in chains.items():
    x = td.clone()
    for t in ch: x = t._reset(TensorDict({}, [B], device=dev), x)
    def step():
        y = td.clone()
        for t in ch: y = t(y)
    print(name, "ms/step %.3f" % tm(step))
