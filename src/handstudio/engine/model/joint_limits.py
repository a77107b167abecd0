"""The template's degrees-of-freedom table and anatomical joint limits (docs/method.md Fig. 2, eq. 18).

Joint-frame convention of the template (see src/handstudio/engine/model/template.py and tools/build_template.py):
every bone b has a fixed frame Q_b whose columns are its local axes in world coordinates,

    local -Z : along the bone, from the joint towards its child (towards the finger tip)
    local +Y : out of the palm side of that segment (palmar / volar direction)
    local +X : = Y x Z, for the right hand the radial (thumb-side) direction of a finger

(the WebXR hand-joint frames of the source file have +Y out of the back of the hand; the
template turns them by pi about their Z axis so that a positive rotation about +X curls a
segment towards the palm).  With that frame

    flexion   = rotation about local X (axis 0); positive = flexion (curl towards the palm),
                negative = extension / hyperextension;
    abduction = rotation about local Y (axis 1); positive turns the segment towards local -X,
                i.e. towards the ulnar (little-finger) side for the fingers and the wrist,
                and dorsally (out of the back of the hand) for the thumb.  For the thumb a
                negative value is palmar abduction (thumb away from the palm).

A bone with two DOFs lists the abduction (Y) row first, then flexion (X), so that
R~_b = R_y(abd) R_x(flex), eq. (4): the ab/adduction axis is fixed in the parent segment
and the flexion axis turns with it (a universal joint).

Sources of the limits (degrees of active motion from the anatomical zero position):
    [AAOS]  American Academy of Orthopaedic Surgeons, "Joint Motion: Method of Measuring and
            Recording", Chicago 1965 (reprinted by the British Orthopaedic Association, 1966);
            normal values as commonly tabulated from it: wrist flexion 80 / extension 70,
            radial deviation 20 / ulnar deviation 30; finger MCP flexion 90 /
            hyperextension 45, PIP flexion 100 / extension 0, DIP flexion 90 / extension 0;
            thumb CMC flexion 15 / extension 20, CMC (palmar) abduction 70 / adduction 0,
            thumb MCP flexion 50 / extension 0, thumb IP flexion 80 / hyperextension 20.
    [TYP]   typical published clinical values where AAOS gives none: finger MCP
            abduction/adduction about 20 degrees either way, thumb MCP ab/adduction about
            10 degrees; these are round figures, not one study's measurements.
    [WIDE]  our own widening where a two-hinge model cannot express the clinical motion
            (thumb CMC opposition combines flexion and abduction about a zero position the
            template's rest pose does not share), or where passive motion is common
            (10 degrees of DIP and 10 of thumb MCP hyperextension).
The limits enter the pose prior (18) as soft barriers, so they only need to be roughly right.
The template's rest pose (the glTF bind pose: fingers nearly straight, thumb slightly
abducted) is taken as the zero of every DOF; it is close to, not exactly, the anatomical zero.
"""
from __future__ import annotations

import math

# (dof name, bone name, axis 0=x flexion / 1=y abduction, min deg, max deg, source tag)
_FINGERS = ("index", "middle", "ring", "pinky")

LIMIT_SOURCES = {
    "AAOS": ('American Academy of Orthopaedic Surgeons, "Joint Motion: Method of Measuring '
             'and Recording", Chicago, 1965 (normal values as commonly tabulated)'),
    "TYP": "typical published clinical values (round figures), where AAOS gives none",
    "WIDE": "widened by HandStudio for a two-hinge joint model or common passive motion",
}


def _joint_dofs():
    rows = [
        ("wrist-dev", "wrist", 1, -20.0, 30.0, "AAOS"),      # radial 20 (-), ulnar 30 (+)
        ("wrist-flex", "wrist", 0, -70.0, 80.0, "AAOS"),     # extension 70, flexion 80
        ("thumb-cmc-abd", "thumb-metacarpal", 1, -70.0, 20.0, "AAOS+WIDE"),  # palmar abd 70 (-)
        ("thumb-cmc-flex", "thumb-metacarpal", 0, -20.0, 50.0, "AAOS+WIDE"),  # ext 20, flex 15->50
        ("thumb-mcp-abd", "thumb-phalanx-proximal", 1, -10.0, 10.0, "TYP"),
        ("thumb-mcp-flex", "thumb-phalanx-proximal", 0, -10.0, 50.0, "AAOS+WIDE"),
        ("thumb-ip-flex", "thumb-phalanx-distal", 0, -20.0, 80.0, "AAOS"),
    ]
    for f in _FINGERS:
        rows += [
            (f"{f}-mcp-abd", f"{f}-finger-phalanx-proximal", 1, -20.0, 20.0, "TYP"),
            (f"{f}-mcp-flex", f"{f}-finger-phalanx-proximal", 0, -45.0, 90.0, "AAOS"),
            (f"{f}-pip-flex", f"{f}-finger-phalanx-intermediate", 0, 0.0, 100.0, "AAOS"),
            (f"{f}-dip-flex", f"{f}-finger-phalanx-distal", 0, -10.0, 90.0, "AAOS+WIDE"),
        ]
    return tuple(rows)


JOINT_DOFS = _joint_dofs()

GLOBAL_DOFS = (
    ("global-rx", 0, -math.pi, math.pi),
    ("global-ry", 1, -math.pi, math.pi),
    ("global-rz", 2, -math.pi, math.pi),
    ("global-tx", 3, -math.inf, math.inf),
    ("global-ty", 4, -math.inf, math.inf),
    ("global-tz", 5, -math.inf, math.inf),
)

CITATION = ("Joint limits: " + LIMIT_SOURCES["AAOS"] + "; " + LIMIT_SOURCES["TYP"]
            + " (finger MCP ab/adduction 20 deg, thumb MCP 10 deg); " + LIMIT_SOURCES["WIDE"]
            + " (thumb CMC flexion to 50 deg and abduction range, 10 deg DIP and thumb MCP"
            " hyperextension). Zero = the template's rest (bind) pose.")


def dof_table(bone_names):
    """The DOF table over `bone_names` (the template's 25 bones).

    Returns (names (D,) tuple of str, bone (D,) list of int (-1 global), axis (D,) list of
    int, theta_min (D,) list of float rad, theta_max (D,) list of float rad, source (D,)
    list of str); the first six rows are the global rotation vector and translation.
    """
    index = {n: i for i, n in enumerate(bone_names)}
    names, bone, axis, lo, hi, src = [], [], [], [], [], []
    for name, ax, a, b in GLOBAL_DOFS:
        names.append(name); bone.append(-1); axis.append(ax); lo.append(a); hi.append(b)
        src.append("global")
    for name, bname, ax, a, b, s in JOINT_DOFS:
        if bname not in index:
            raise KeyError(f"DOF {name}: bone {bname!r} is not in the skeleton")
        names.append(name); bone.append(index[bname]); axis.append(ax)
        lo.append(math.radians(a)); hi.append(math.radians(b)); src.append(s)
    return tuple(names), bone, axis, lo, hi, src
