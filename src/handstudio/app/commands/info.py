"""`handstudio info [MODEL] [--json]`: the facts of the template or of a model file."""
from __future__ import annotations

import json

import numpy as np


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="facts of the template or a model file (sizes, manifoldness, DOFs)",
        description="Print control vertices, triangles, whether the control mesh is a closed "
                    "2-manifold, bones, degrees of freedom, K, side and the limit surface's "
                    "distance to the template's source mesh. Without MODEL: the shipped "
                    "right-hand template.")
    p.add_argument("model", nargs="?", help="a HandStudio model file (.npz); default: the template")
    p.add_argument("--left", action="store_true", help="with no MODEL: the mirrored left template")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(run=run)


def model_facts(model) -> dict:
    """A JSON-ready dict of a HandModel's facts."""
    from handstudio.engine.model.template import mesh_facts

    topo = mesh_facts(model.faces, model.n_vertices, model.V[0])
    if topo["closed"]:
        topo["genus"] = (2 - topo["euler"]) // 2
    joint_dofs = int(np.sum(np.asarray(model.dof_bone) >= 0))
    facts = {
        "side": model.side,
        "control_vertices": model.n_vertices,
        "triangles": int(len(model.faces)),
        "closed_manifold": topo["manifold"],
        "topology": topo,
        "bones": model.n_bones,
        "dofs": model.n_dofs,
        "joint_dofs": joint_dofs,
        "global_dofs": model.n_dofs - joint_dofs,
        "K": model.K,
        "limit_to_source_mm": _limit_to_source(model.meta),
    }
    return facts


def _limit_to_source(meta: dict):
    """meta["limit_to_source_mm"] as {"mean": .., "max": ..} (accepts a dict or a pair)."""
    v = meta.get("limit_to_source_mm") if isinstance(meta, dict) else None
    if v is None:
        return None
    if isinstance(v, dict):
        return {k: float(v[k]) for k in v if isinstance(v[k], (int, float))}
    if isinstance(v, (list, tuple)) and len(v) >= 2:
        return {"mean": float(v[0]), "max": float(v[1])}
    return None


def _load(args):
    if args.model:
        from handstudio.engine.model.hand_model import load_model

        return load_model(args.model), str(args.model)
    from handstudio.engine.model.template import load_template

    side = "left" if args.left else "right"
    return load_template(side=side), f"template ({side})"


def run(args) -> int:
    model, source = _load(args)
    facts = {"source": source, **model_facts(model)}
    if args.json:
        print(json.dumps(facts, indent=None, sort_keys=True))
        return 0
    topo = facts["topology"]
    lines = [
        f"model:             {source}",
        f"side:              {facts['side']}",
        f"control vertices:  {facts['control_vertices']}",
        f"triangles:         {facts['triangles']}",
        f"closed manifold:   {'yes' if facts['closed_manifold'] else 'no'}"
        f"  (edges {topo['n_edges']}, Euler characteristic {topo['euler']}"
        + (f", genus {topo['genus']}" if "genus" in topo else "") + ")",
        f"bones:             {facts['bones']}",
        f"DOFs:              {facts['dofs']}  ({facts['global_dofs']} global + "
        f"{facts['joint_dofs']} joint)",
        f"K (shape basis):   {facts['K']}",
    ]
    lts = facts["limit_to_source_mm"]
    if lts:
        keys = [k for k in ("mean", "max") if k in lts] or list(lts)
        parts = ", ".join(f"{k} {lts[k]:.3f} mm" for k in keys)
        if "max_outside_wrist_region" in lts:
            parts += f" (away from the wrist cut: max {lts['max_outside_wrist_region']:.3f} mm)"
        lines.append(f"limit surface to source mesh: {parts}")
    else:
        lines.append("limit surface to source mesh: not recorded in this model")
    print("\n".join(lines))
    return 0
