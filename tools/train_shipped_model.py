"""Rebuild src/handstudio/resources/model_synthetic.npz, the model HandStudio ships (K = 3).

    python -m tools.train_shipped_model [--out src/handstudio/resources/model_synthetic.npz]

It is trained by `handstudio train` on a synthetic dataset written by `handstudio synth`
(16 subjects x 4 frames, full 3D point clouds, 500 points each, seed 2026), with a
shortened Algorithm 1 (2 LocalOpts of 10 LM iterations per stage; a few minutes on a
2-core machine). It is derived from the template (src/handstudio/resources/template_right.npz, MIT; see
src/handstudio/resources/LICENSE-template.md) and our own synthetic data, nothing else.
"""
from __future__ import annotations

import argparse
import tempfile

from handstudio.app.cli import main as handstudio


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.train_shipped_model")
    ap.add_argument("--out", default="src/handstudio/resources/model_synthetic.npz")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        code = handstudio(["synth", f"{tmp}/data", "--subjects", "16", "--frames", "4",
                           "--kind", "3d", "--points", "500", "--seed", "2026", "--quiet"])
        if code:
            return code
        return handstudio(["train", f"{tmp}/data", "--components", "3", "--out", args.out,
                           "--repeats", "2", "--iterations", "10", "--points", "500",
                           "--checkpoint", f"{tmp}/checkpoint.npz"])


if __name__ == "__main__":
    raise SystemExit(main())
