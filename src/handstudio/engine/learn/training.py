"""Training a model on a dataset: Algorithm 1 (engine.learn.trainer) on this process's
threads or on a Dask cluster (engine.learn.distributed), with checkpoints.

    model, state = train_model(template, subjects, TrainOptions(K=3), init="rigid",
                               checkpoint_path="model.checkpoint.npz")

This module is the one place that chooses the backend: the threaded Trainer and the
DaskTrainer (a Trainer whose frames live on the workers) both sit below it, so neither
imports the other's chooser.
"""
from __future__ import annotations

import time

import numpy as np

from handstudio.engine.core.cluster import Cluster
from handstudio.engine.fit.result import error_stats
from handstudio.engine.learn.distributed import DaskTrainer
from handstudio.engine.learn.trainer import (Trainer, TrainOptions, checkpoint_sizes,
                                             compile_training_kernels, fingerprint, load_checkpoint,
                                             save_checkpoint)
from handstudio.engine.model.hand_model import HandModel


def train_model(template: HandModel, subjects, options: TrainOptions = TrainOptions(),
                groups=None, init="rigid", progress=None, cancel=None,
                checkpoint_path=None, names=None, notice=None, scheduler=None, workers=None):
    """Learn a model (Algorithm 1). Returns (HandModel, TrainState).

    With checkpoint_path the state is saved after every LocalOpt and an existing
    checkpoint of the same data and options is resumed; notice(text), if given, is told
    so (which file, how many LocalOpts it already holds, its energy).

    On threads of this process by default (TrainOptions.threads). With `scheduler` (a
    Dask scheduler address or a distributed.Client) or `workers` (a local cluster of that
    many processes) on Dask instead (engine.learn.distributed: every worker holds a block
    of the subjects; the same result up to rounding, the same checkpoints).
    """
    if scheduler is None and workers is None:
        return _train(Trainer(template, subjects, options, groups), template, subjects,
                      options, init, progress, cancel, checkpoint_path, names, notice)

    # the kernels' first calls here: the worker processes load them from numba's disk cache
    compile_training_kernels()
    cluster = Cluster(scheduler, 2 if workers is None else workers, what="training")
    if cluster.note and notice is not None:
        notice(cluster.note)                     # local workers capped by the cores
    with cluster as client:
        trainer = DaskTrainer(template, subjects, options, groups, client=client)
        try:
            model, state = _train(trainer, template, subjects, options, init, progress, cancel,
                                  checkpoint_path, names, notice)
        finally:
            trainer.close()
    model.meta["dask"] = {"shards": len(trainer.ranges), "recoveries": trainer.recoveries,
                          "blocks": [list(r) for r in trainer.ranges],
                          "bytes_per_pcg_iteration": trainer.traffic_summary()["per_pcg_iteration"]}
    return model, state


def _train(trainer, template, subjects, options, init, progress, cancel, checkpoint_path,
           names, notice):
    """train_model's work with a Trainer (threads) or a DaskTrainer."""
    fp = fingerprint(subjects, options)
    state = (load_checkpoint(checkpoint_path, fp, checkpoint_sizes(trainer, options))
             if checkpoint_path else None)
    resumed = state is not None
    if resumed and notice is not None:
        n_all = sum(st.repeats for st in options.schedule)
        done = len(state.history)
        last = f", E={state.history[-1]['energy']:.4e}" if state.history else ""
        notice(f"resuming from {checkpoint_path}: {done} of {n_all} LocalOpts done{last}")
    if state is None:
        state = trainer.initial_state(init)
        if checkpoint_path:
            save_checkpoint(state, checkpoint_path, fp)
    t0 = time.perf_counter()
    cb = (lambda st: save_checkpoint(st, checkpoint_path, fp)) if checkpoint_path else None
    state = trainer.run(state, progress, cancel, cb)
    E, terms, dists = trainer.energy(state, options.schedule[-1].kernel)
    skin_learned = any("skin" in s.free for s in options.schedule)
    weights = trainer.weights_of(state)
    meta = dict(template.meta)
    meta.update({"trained": True, "K": options.K, "subjects": len(subjects),
                 "frames": sum(len(f) for f in subjects), "points": trainer.n_points,
                 "energy": E, "terms": terms, "train_error": error_stats(
                     [d for ds in dists for d in ds]),
                 "betas": state.betas.tolist(), "groups": list(trainer.groups),
                 "subject_names": list(names or []), "resumed": resumed,
                 "seconds": time.perf_counter() - t0,
                 "options": {"K": options.K, "l_arap": options.l_arap, "l_offset": options.l_offset,
                             "l_skin": options.l_skin, "skin_dilate": options.skin_dilate,
                             "schedule": [vars(s) for s in options.schedule]},
                 "skin_learned": skin_learned,
                 "skin_training": {        # (meta["skin_weights"] keeps the template's source)
                     "support": ("template nonzeros" if options.skin_dilate == 0
                                 else "template nonzeros dilated by one vertex ring"),
                     "n_free": trainer.skin.n if skin_learned else 0,
                     "row_sum_min": float(weights.sum(axis=1).min()),
                     "row_sum_max": float(weights.sum(axis=1).max()),
                     "max_change": float(np.abs(weights - template.weights).max())},
                 "history": state.history})
    return trainer.model_of(state).with_basis(state.V, state.L, weights, meta=meta), state
