import json, sys, numpy as np
from collections import defaultdict
from scipy.spatial.transform import Rotation as R

def load(path):
    eps = defaultdict(list)
    for line in open(path):
        d = json.loads(line); eps[d["episode"]].append(d)
    return [sorted(v, key=lambda d: d["step"]) for v in eps.values()]

def off(frame, a, b):
    o = {x["id"]: x for x in frame["objects"]}
    A, B = o[a], o[b]
    d = np.array(A["center"]) - np.array(B["center"])
    q = B.get("orientation")
    if q is not None:  # wxyz?
        w, x, y, z = q
        d = R.from_quat([x, y, z, w]).inv().apply(d)
    return d

task, a, b = sys.argv[1], sys.argv[2], sys.argv[3]
MARGIN=float(sys.argv[4]); FLOOR=float(sys.argv[5])
root = f"/work/ms/{task}"
demos = load(f"{root}/train/demos.jsonl")
g = np.array([off(e[-1], a, b) for e in demos])
med = np.median(g, 0); dev = np.abs(g - med).max(0)
print("train goal offsets median", med.round(4), "max dev", dev.round(4))
def report(name, eps, last=False):
    ds = []
    for e in eps:
        fr = e[-max(1, int(0.03*len(e))):] if last else e
        devs = [np.abs(off(f, a, b) - med) / (dev*MARGIN + FLOOR) for f in fr]
        ds.append(min(np.max(x) for x in devs))
    ds = np.array(ds)
    print(f"{name:22s} n={len(ds):3d} min-over-frames of max-axis dev (tol units): ", np.round(np.sort(ds), 2))
report("fresh succ (last 3%)", load(f"{root}/fresh/demos.jsonl"), last=True)
report("fresh failures", load(f"{root}/fresh/failures.jsonl"))
report("train failures", load(f"{root}/train/failures.jsonl"))
import glob
for p in sorted(glob.glob(f"{root}/negatives/*.jsonl")):
    report(p.split("/")[-1], load(p))
