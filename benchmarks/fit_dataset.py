"""`handstudio fit DATASET` on Dask vs fitting the subjects one after another (issue 16).

    python -m benchmarks.fit_dataset [--subjects 20] [--frames 5] [--workers 2]
                                     [--schedule fast] [--points 1000] [--repeat 2]
                                     [--cache DIR]

Data: a `handstudio synth` dataset (engine.data.synth.generate_dataset, 3D, seed 0,
--subjects x --frames, the default points per frame), made once into --cache.
Both sides do the same work per subject, what engine.jobs.dataset_fit does: read its frames,
fit_subject with the automatic initialisation and the --schedule, score the ground truth,
write the result file.
  one after another  in this process, subject by subject (the strictest baseline: no
                     process start or kernel loading per subject, as 20 separate
                     `handstudio fit SUBJECT` runs would pay)
  dask               engine.jobs.dataset_fit.fit_dataset with a LocalCluster of --workers
                     processes, timed from the call (the cluster's start included) and,
                     apart, the part after the cluster started
Each side runs --repeat times, in the order dask, one after another, one after another,
dask, ... (so that a machine whose speed drifts during the run, as a shared virtual machine's
does by 10-15 % here, favours neither side); the times are the sums over the repeats.
Ratio = one after another / dask (goal at 20 subjects, 2 workers: >= 1.7). Also the CPU
seconds of each side (this process; the workers' from their rusage) and the largest
difference of the subjects' RMSE between the two (the same fits). On a machine shared with
other work, the wall-time ratio also reflects how much of the CPUs each side got: the load
average is reported before and after. Prints one JSON line.
"""
import argparse  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from benchmarks._common import emit, load_report  # first: thread env
from handstudio.engine.data.depth import DepthOptions  # noqa: E402
from handstudio.engine.jobs.dataset_fit import fit_dataset  # noqa: E402
from handstudio.engine.fit.result import save_result  # noqa: E402
from handstudio.engine.fit.schedules import fit_schedule  # noqa: E402
from handstudio.engine.fit.subject import default_options, fit_subject  # noqa: E402
from handstudio.engine.data.ground_truth import score_result  # noqa: E402
from handstudio.engine.fit.kernel_warmup import compile_kernels  # noqa: E402
from handstudio.engine.formats.recording import read_dataset  # noqa: E402
from handstudio.engine.model.store import default_model  # noqa: E402


def dataset(cache: Path, S: int, F: int) -> Path:
    from handstudio.engine.data.synth import generate_dataset
    path = cache / f"fit_dataset_3d_S{S}_F{F}_seed0"
    if not (path / "synth.json").is_file():
        tmp = cache / (path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        generate_dataset(tmp, S, F, kind="3d", seed=0)
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
    return path


def one_after_another(ds_path: Path, out: Path, model, schedule: str, points: int) -> dict:
    options = default_options(model, schedule=fit_schedule(schedule))
    depth = DepthOptions(max_points=points)
    rmse = {}
    out.mkdir(parents=True, exist_ok=True)
    t, c = time.perf_counter(), time.process_time()
    for sub in read_dataset(ds_path):
        frames = list(sub.frames(depth))
        res = fit_subject(model, frames, init="auto", options=options, score_truth=False)
        gt = score_result(res)
        if gt is not None:
            res.report["ground_truth"] = gt
        save_result(res, out / f"{sub.name}.npz")
        rmse[sub.name] = res.report["rmse_mm"]
    return {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "rmse": rmse}


def _rusage_cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def on_dask(ds_path: Path, out: Path, model, schedule: str, points: int, workers: int) -> dict:
    from handstudio.engine.core.cluster import Cluster
    t = time.perf_counter()
    c = time.process_time()
    with Cluster(None, workers, what="the benchmark") as client:
        started = time.perf_counter()
        summary = fit_dataset(ds_path, out, model=model, schedule=schedule, points=points,
                              scheduler=client)
        end = time.perf_counter()
        worker_cpu = sum(client.run(_rusage_cpu).values())
    return {"wall_s": end - t, "wall_after_cluster_start_s": end - started,
            "cluster_start_s": started - t, "cpu_s_driver": time.process_time() - c,
            "cpu_s_workers": worker_cpu, "done": summary["done"],
            "rmse": {r["subject"]: r["rmse_mm"] for r in summary["subjects"]}}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.fit_dataset")
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--schedule", default="fast")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "handstudio-bench"))
    a = ap.parse_args(argv)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    ds_path = dataset(cache, a.subjects, a.frames)
    model = default_model()
    compile_kernels()
    load0 = load_report()
    print(f"== benchmark fit_dataset: {a.subjects} subjects x {a.frames} frames, {a.workers} "
          f"workers, schedule {a.schedule}; load {load0['loadavg']} on {load0['cpus']} CPUs ==",
          flush=True)
    runs = {"dask": [], "seq": []}
    with tempfile.TemporaryDirectory() as tmp:
        order = [("dask", "seq"), ("seq", "dask")]
        for r in range(a.repeat):
            for side in order[r % 2]:
                where = Path(tmp) / f"{side}{r}"
                if side == "dask":
                    dk = on_dask(ds_path, where, model, a.schedule, a.points, a.workers)
                    runs["dask"].append(dk)
                    print(f"dask ({a.workers} workers): {dk['wall_s']:.1f} s "
                          f"({dk['cluster_start_s']:.1f} s cluster start), load "
                          f"{load_report()['loadavg']}", flush=True)
                else:
                    sq = one_after_another(ds_path, where, model, a.schedule, a.points)
                    runs["seq"].append(sq)
                    print(f"one after another: {sq['wall_s']:.1f} s, load "
                          f"{load_report()['loadavg']}", flush=True)
                shutil.rmtree(where, ignore_errors=True)
    diff = max(abs(d["rmse"][n] - s_["rmse"][n]) / s_["rmse"][n]
               for d in runs["dask"] for s_ in runs["seq"] for n in s_["rmse"])
    total = lambda side, key: sum(x[key] for x in runs[side])     # noqa: E731
    ratio = total("seq", "wall_s") / total("dask", "wall_s")
    ratio_started = total("seq", "wall_s") / total("dask", "wall_after_cluster_start_s")
    per_run = [round(s_["wall_s"] / d["wall_s"], 3) for s_, d in zip(runs["seq"], runs["dask"])]
    print(f"{ratio:.2f}x faster on Dask over {a.repeat} run(s) of each (goal >= 1.7; per run "
          f"{per_run}); {ratio_started:.2f}x after the cluster started; RMSE differ by at "
          f"most {diff:.1e} relative")
    emit({"benchmark": "fit_dataset", "subjects": a.subjects, "frames": a.frames,
          "workers": a.workers, "schedule": a.schedule, "load_start": load0,
          "load_end": load_report(), "repeat": a.repeat,
          "one_after_another": [{k: v for k, v in x.items() if k != "rmse"} for x in runs["seq"]],
          "dask": [{k: v for k, v in x.items() if k != "rmse"} for x in runs["dask"]],
          "ratio": ratio, "ratio_per_run": per_run, "ratio_after_cluster_start": ratio_started,
          "goal_met": bool(ratio >= 1.7), "rmse_max_rel_diff": diff})


if __name__ == "__main__":
    main()
