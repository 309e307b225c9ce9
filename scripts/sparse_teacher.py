"""Teacher with the suite's model on the forward case with all 26 or only 5 training views, at a
longer budget than the suite's 400 steps: does the sparse-view failure appear once the teacher is
not budget-limited?

    python scripts/sparse_teacher.py N_VIEWS STEPS      # e.g. 26 2000 and 5 2000

Prints the held-out PSNR (4 test views, all pixels) and the periodic curve as one JSON line;
the checkpoint goes to runs/sparse_teacher/.
"""
import argparse, json, sys
from pathlib import Path
import torch
from nerdf.bench import stability as st
from nerdf.train.teacher_training import train_teacher
n = int(sys.argv[1]); steps = int(sys.argv[2])
torch.set_num_threads(1)
a = argparse.Namespace(quick=False, seeds=None, scene_views=None, sparse=None, factors=None,
    teacher_steps=None, steps=None, batch=None, data=None, real=None, factor=None, scene=None)
s = st.stability_settings(a)
case = st.Case("forward" if n == 26 else f"sparse-{n}", "builtin:forward", n_train=None if n == 26 else n)
ds, _ = st._load_case(case, s, Path("runs/scenes"), print)
out = Path(f"runs/sparse_teacher/n{n}_{steps}.pt"); out.parent.mkdir(parents=True, exist_ok=True)
m = train_teacher(ds, "nerf", out, steps=steps, batch_rays=512, seed=0, log=lambda x: None,
                  config=dict(s["teacher"]), eval_every=steps // 4, eval_views=4, eval_stride=1,
                  final_eval_stride=1)
print(json.dumps({"views": len(ds.split["train"]), "steps": m["steps"], "psnr_test": m["psnr_test"],
                  "curve": m.get("curve", m.get("history"))}))
