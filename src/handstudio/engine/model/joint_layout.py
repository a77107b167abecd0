"""The 21-point hand joint layout the public depth datasets share (BigHand2.2M/HANDS2017,
MSRA15; NYU and ICVL map onto a part of it), and where each point sits on the model.

    index  name           model (engine.model.template bone names)
    0      wrist          the head of bone "wrist"
    1-4    thumb_cmc, thumb_mcp, thumb_ip, thumb_tip
    5-8    index_mcp, index_pip, index_dip, index_tip
    9-12   middle_...     13-16 ring_...     17-20 pinky_...

Order as MediaPipe and most recent work: the wrist, then each finger from its root to its
tip. A finger's MCP, PIP and DIP are the heads (joint centres) of its proximal,
intermediate and distal phalanx bones; the thumb's CMC, MCP and IP those of its metacarpal,
proximal and distal phalanx. The datasets' four thumb points (MSRA's thumb_mcp/pip/dip/tip,
HANDS2017's TMCP/TPIP/TDIP/TTIP) are the same four, root to tip, under other names.

Tips are on the skin, not at a bone's head: the template's "*-tip" bones end about 10 mm
inside the fingertip (annotated tips are the end of the finger). engine.model.hand_joints places
each tip on the limit surface (module docstring there).
"""
from __future__ import annotations

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
FINGER_JOINTS = {"thumb": ("cmc", "mcp", "ip", "tip")} | {
    f: ("mcp", "pip", "dip", "tip") for f in FINGERS[1:]}
JOINT_NAMES = ("wrist",) + tuple(f"{f}_{j}" for f in FINGERS for j in FINGER_JOINTS[f])
N_JOINTS = len(JOINT_NAMES)                  # 21
TIPS = tuple(JOINT_NAMES.index(f"{f}_tip") for f in FINGERS)

# the template's bone whose head is each non-tip joint; tips: the distal bone they extend
_BONE_FINGER = {"thumb": "thumb", "index": "index-finger", "middle": "middle-finger",
                "ring": "ring-finger", "pinky": "pinky-finger"}
_BONE_PART = {"thumb": ("metacarpal", "phalanx-proximal", "phalanx-distal", "tip"),
              "other": ("phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")}


def joint_bones() -> tuple:
    """(21,) the bone name each joint is computed from (tips: the "*-tip" bone, whose
    direction from its parent defines where the tip meets the skin)."""
    out = ["wrist"]
    for f in FINGERS:
        parts = _BONE_PART["thumb" if f == "thumb" else "other"]
        out.extend(f"{_BONE_FINGER[f]}-{p}" for p in parts)
    return tuple(out)


def finger_of(joint: int) -> str:
    """"wrist" or the finger of joint index `joint`."""
    name = JOINT_NAMES[joint]
    return name.split("_")[0]
