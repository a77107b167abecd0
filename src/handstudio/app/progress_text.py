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
    if info.get("stage") == "checking the fit":
        return "checking the fit (points, size, depth unit, left or right hand)"
    if info.get("initial"):
        return "initial poses found: fitting"
    text = f"iteration {info.get('iteration', info.get('step', 0))}"
    if "energy" in info:
        text += f"  E={info['energy']:.4e}"
    stage = info.get("stage")
    return text + (f"  {stage}" if stage else "")


# A fit's one bar (app.state.StatusModel): its phases in order and the share of the bar
# each one fills. Compiling (and waiting for a background compile) has no known length:
# the bar is busy. The initialisation fills the first INIT_SHARE, the LM iterations up to
# LM_END, the plausibility check the rest; a finished fit is 100 %.
FIT_PHASES = ("waiting", "compiling", "initialising", "iterating", "checking")
INIT_SHARE = 0.30
LM_END = 0.95


def fit_phase(info: dict) -> tuple:
    """(phase, fraction of the whole fit or None when not known) of a fit's progress
    message (app.fit_process's protocol): "compiling" (None), "initialising" (0 ..
    INIT_SHARE by the initialisation's steps), "iterating" (INIT_SHARE .. LM_END by the LM's
    step of total) or "checking" (LM_END)."""
    if info.get("phase") == "compiling":
        return "compiling", None
    if info.get("phase") == "initialising":
        step, total = info.get("step", 0), info.get("total", 0)
        return "initialising", INIT_SHARE * (step / total if total else 0.0)
    if info.get("stage") == "checking the fit":
        return "checking", LM_END
    if info.get("initial"):
        return "iterating", INIT_SHARE
    step, total = info.get("step", 0), info.get("total", 0)
    if "energy" in info or total:
        return "iterating", INIT_SHARE + (LM_END - INIT_SHARE) * (min(step / total, 1.0)
                                                                 if total else 0.0)
    return "iterating", None
