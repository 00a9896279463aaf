#!/usr/bin/env python3
"""Summarises a `voxmix view --trace` log written by tools/bench-view (argument: its output
folder): edit -> preview on screen, UI-only frames, the refined frame, and the screenshot's
3D view against `voxmix render --session` of the saved session."""
import json
import re
import sys

import numpy as np
from PIL import Image

out = sys.argv[1]
rows = [json.loads(l) for l in open(f"{out}/trace.jsonl")]
frames = [r for r in rows if r["kind"] == "frame"]
renders = [r for r in rows if r["kind"] == "render"]


def pct(xs, q):
    return float(np.percentile(np.array(xs), q)) if xs else float("nan")


def line(name, xs, target=""):
    print(f"| {name} | {len(xs)} | {pct(xs, 50):.1f} | {pct(xs, 95):.1f} | {max(xs) if xs else float('nan'):.1f} | {target} |")


lat = [f["input_to_screen_ms"] for f in frames if f.get("input_to_screen_ms") is not None]
ui_only = [f for f in frames if not f["rendered"]]
preview = [r for r in renders if r["interacting"]]
print("| quantity | n | p50 ms | p95 ms | max ms | target |")
print("|---|---:|---:|---:|---:|---|")
line("edit -> updated preview on screen", lat, "p95 <= 100 ms")
line("UI-only frame (no ray cast), total", [f["frame_ms"] for f in ui_only], "<= 16 ms")
line("  of which egui pass", [f["ui_ms"] for f in ui_only])
line("  of which tessellation", [f["tessellate_ms"] for f in ui_only])
line("  of which draw + present", [f["draw_ms"] for f in ui_only])
for part, name in [("wait_ms", "waiting for the previous frame's draw"),
                   ("acquire_ms", "acquiring the swapchain image"),
                   ("record_ms", "recording the draw"), ("submit_ms", "submitting"),
                   ("present_ms", "presenting")]:
    if all(part in f for f in ui_only):
        line(f"    {name}", [f[part] for f in ui_only])
line("preview ray cast + upload", [r["render_ms"] + r["upload_ms"] for r in preview])
bands = [r for r in renders if "band_blocks" in r]
band_frames = [f for f in frames if f["rendered"] and not f["interacting"] and f.get("downscale") == 1]
line("refinement band (ray cast + upload)", [r["render_ms"] + r["upload_ms"] for r in bands])
line("frame while refining (the UI stays live)", [f["frame_ms"] for f in band_frames])
print("preview divisors:", sorted({r["downscale"] for r in preview}))
done = [r for r in renders if r.get("refined")]
last = done[-1]["refined"] if done else None
if last:
    print(f"last refinement ({done[-1]['width']}x{done[-1]['height']}): {last['bands']} bands, "
          f"{last['wall_ms']:.1f} ms from its start to its last band on screen, ray casts "
          f"{last['render_ms']:.1f} ms (GPU {last['gpu_ms']:.1f} ms)")
log = open(f"{out}/render.log").read()
m = re.search(r"([0-9.]+) ms GPU", log)
w = re.search(r"([0-9.]+) s wall", log)
if m and w and last:
    print(f"voxmix render --session: {m.group(1)} ms GPU, {w.group(1)} s wall; refinement wall / "
          f"render GPU = {last['wall_ms'] / float(m.group(1)):.2f} (target <= 1.3), "
          f"/ render wall = {last['wall_ms'] / 1e3 / float(w.group(1)):.2f}")
view_log = open(f"{out}/view.log").read()
vm = re.search(r"view at \[([0-9.]+), ([0-9.]+)\]", view_log)
shot = np.asarray(Image.open(f"{out}/shot.png").convert("RGB")).astype(int)
ref = np.asarray(Image.open(f"{out}/ref.png").convert("RGB")).astype(int)
x0, y0 = int(float(vm.group(1))), int(float(vm.group(2)))
h, w_ = ref.shape[:2]
diff = np.abs(shot[y0:y0 + h, x0:x0 + w_] - ref)
print(f"refined view vs voxmix render --session ({w_}x{h}): max |diff| = {diff.max()}/255, "
      f"pixels differing: {(diff.max(axis=2) > 0).sum()}")
