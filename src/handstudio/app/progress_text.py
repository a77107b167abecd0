"""One line of text for a fit's progress message (engine.fit.subject: the initialisation's
steps, then the LM's), shared by `handstudio fit`'s progress bar and the window's status
bar."""
from __future__ import annotations


def describe(info: dict) -> str:
    """"initialising frame 2 of 4: orienting" ("initialising frames 1 (articulating),
    2 (orienting) of 4" while frames are searched side by side), or "iteration 12
    E=1.2345e-03  stage 1/2 (cauchy) LocalOpt 1/4" for an LM iteration."""
    if info.get("phase") == "compiling":
        return info.get("stage") or "compiling the fitting kernels"
    if info.get("phase") == "initialising":
        running = info.get("running") or []
        if len(running) > 1 and "frames" in info:      # frames searched side by side
            each = ", ".join(f"{f} ({st})" for f, st in running)
            return f"initialising frames {each} of {info['frames']}"
        if "frame" in info and "frames" in info:
            where = f" frame {info['frame']} of {info['frames']}"
        else:
            where = ""
        stage = info.get("stage")
        return f"initialising{where}" + (f": {stage}" if stage else "")
    text = f"iteration {info.get('iteration', info.get('step', 0))}"
    if "energy" in info:
        text += f"  E={info['energy']:.4e}"
    stage = info.get("stage")
    return text + (f"  {stage}" if stage else "")
