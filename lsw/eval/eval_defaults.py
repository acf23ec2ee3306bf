"""Where ``lsw eval`` / ``lsw batch`` evaluate, and how much, when the options are left at their defaults.

Device (``eval_device``): ``--device`` if given; else the device the run used (metrics.json "device", written
by ``lsw run``) when this machine has it; else CUDA when present, otherwise the CPU. The choice and its
reason are printed and recorded in eval.json ("device", "device_source").

Amount (``EvalPlan``): on CUDA the paper's protocol (30000 refinement iterations, 1000 novel views of the
mesh depth L1, 200000 points per mesh for accuracy / completion). On the CPU the options left unset are
scaled so that an evaluation finishes in minutes, and eval.json says so ("defaults"):

- refinement iterations scaled to the refinement image size: ``CPU_PIXEL_ITERATIONS / (W·H)`` clamped to
  [CPU_MIN_ITERATIONS, CPU_MAX_ITERATIONS] (64×48: 391, 160×120 and larger: 100): the first iterations of
  the paper's recipe, as the 3DGS 7K model is the first 7000 of its 30K run — below 500 iterations that is
  optimisation without densification (on the 64×48 synthetic job, 391 iterations with the schedule
  compressed to fit, i.e. densifying, grew the map from 30K to 115K Gaussians and took 94 s, against 23 s
  for 300 iterations without, for +0.05 dB PSNR), and the cap keeps the opacity reset at 3000 out of it;
- CPU_MESH_VIEWS novel views and CPU_MESH_POINTS points per mesh (the 500×500 ray casts and the nearest-
  neighbour queries of a partial reconstruction against a whole room are what a CPU spends its time on).

Any option given explicitly is used as given (``--refine-iterations 30000`` is the paper's on any device).
"""
from __future__ import annotations

from dataclasses import dataclass

PAPER_ITERATIONS = 30000
PAPER_MESH_VIEWS = 1000
PAPER_MESH_POINTS = 200000
CPU_PIXEL_ITERATIONS = 1_200_000     # iterations × refinement pixels of the CPU default
CPU_MIN_ITERATIONS = 100
CPU_MAX_ITERATIONS = 2000
CPU_MESH_VIEWS = 50
CPU_MESH_POINTS = 20000


def eval_device(requested, metrics: dict) -> tuple[str, str]:
    """(Warp device name, why): ``requested`` (--device) if not None, else the run's device from its
    metrics.json record when present here, else cuda:0 when CUDA is present, otherwise cpu."""
    import warp as wp
    if requested is not None:
        return str(wp.get_device(requested)), "--device"
    n_cuda = wp.get_cuda_device_count()
    ran_on = metrics.get("device") if isinstance(metrics, dict) else None
    if isinstance(ran_on, str) and ran_on.startswith("cuda"):
        index = ran_on.partition(":")[2]
        if n_cuda and (index == "" or (index.isdigit() and int(index) < n_cuda)):
            return str(wp.get_device(ran_on)), "the run's device (metrics.json)"
        if n_cuda:
            return "cuda:0", f"the run used {ran_on}, which this machine lacks; its first GPU"
        return "cpu", f"the run used {ran_on}; no CUDA device here"
    if ran_on == "cpu":
        return "cpu", "the run's device (metrics.json)"
    if n_cuda:
        return "cuda:0", "no device recorded in metrics.json; CUDA present"
    return "cpu", "no device recorded in metrics.json; no CUDA device"


@dataclass
class EvalPlan:
    """The amounts an evaluation runs with, and for each one left unset the rule that chose it."""
    refine_iterations: int
    mesh_views: int
    mesh_points: int
    defaults: dict                # option -> rule, for the options left unset


def eval_plan(device: str, refine_size, refine_iterations=None, mesh_views=None, mesh_points=None) -> EvalPlan:
    """``refine_size``: (width, height) of the refinement images, or None when there is no refinement."""
    cpu = str(device).startswith("cpu")
    rules = {}
    if refine_iterations is None:
        if cpu and refine_size is not None:
            pixels = int(refine_size[0]) * int(refine_size[1])
            refine_iterations = int(min(CPU_MAX_ITERATIONS, max(CPU_MIN_ITERATIONS,
                                                                round(CPU_PIXEL_ITERATIONS / pixels))))
            rules["refine_iterations"] = (f"CPU default: {CPU_PIXEL_ITERATIONS} / ({refine_size[0]}x{refine_size[1]} "
                                          f"pixels) in [{CPU_MIN_ITERATIONS}, {CPU_MAX_ITERATIONS}], the first "
                                          f"iterations of the paper's recipe (--refine-iterations "
                                          f"{PAPER_ITERATIONS}: the paper's)")
        else:
            refine_iterations = PAPER_ITERATIONS
            rules["refine_iterations"] = "the paper's"
    if mesh_views is None:
        mesh_views = CPU_MESH_VIEWS if cpu else PAPER_MESH_VIEWS
        rules["mesh_views"] = (f"CPU default (--mesh-views {PAPER_MESH_VIEWS}: the paper's)" if cpu else "the paper's")
    if mesh_points is None:
        mesh_points = CPU_MESH_POINTS if cpu else PAPER_MESH_POINTS
        rules["mesh_points"] = (f"CPU default (--mesh-points {PAPER_MESH_POINTS}: the paper's)" if cpu
                                else "the paper's")
    return EvalPlan(int(refine_iterations), int(mesh_views), int(mesh_points), rules)
