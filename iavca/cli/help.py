"""The examples and the table legend the commands' ``--help`` ends with (one place, so that
``docs/cli.md``, generated from ``--help``, says the same)."""

from __future__ import annotations

import argparse

#: What each column of the per-pose quality table (``iavca repose``, ``iavca batch``) means.
COLUMN_LEGEND = """\
table columns:
  inverted       elements inverted after the quality gate (target 0)
  repaired_from  elements the deformer left inverted, before the repair
  SJ<0.2 %       share of elements with scaled Jacobian below 0.2 (target <= 1 %)
  SJ p1, min SJ  the 1st percentile and the smallest scaled Jacobian
  min dihedral   the smallest dihedral angle (deg)
  min alt mm     the smallest element altitude (an explicit solver's step: altitude / wave speed)
  soft vol %     change of the soft tissue's volume from rest
  rigidity mm    how far a bone node is from its segment's rigid motion (0 to rounding)
  soft in bone   soft-tissue nodes inside a bone of another segment (target 0)
  skin in body   skin nodes inside other tissue (the body overlapping itself; target 0)
  skin x         pairs of skin triangles crossing each other (target 0)
  skin fix mm    how far the gate moved a skin node beyond the volume restoration's bulge
  bulge mm       the volume restoration's largest skin offset (+ outwards)
  follow deg     with --osim of a user's model: the largest angle between a bone's rotation
                 relative to its parent and the model's (target <= 0.5; - when the template drives)
  s              seconds the pose took"""

EXAMPLES = {
    "quality": """\
examples:
  iavca quality body.k
  iavca quality body.k --json --dt-us 0.3
  iavca quality out/walking.xdmf            # a motion of iavca repose: one row per frame""",
    "convert": """\
examples:
  iavca convert body.k body.vtu
  iavca convert pose.vtu pose.k --contact --control      # a deck LS-DYNA runs
  iavca convert pose.vtu pose.inp --step gravity         # then: ccx pose
  iavca convert out/walking.xdmf --frame 3 f3.k          # one frame of a motion
  iavca convert out/walking.xdmf frames/f.vtu            # every frame: frames/f_0000.vtu, ...""",
    "repose": """\
examples:
  iavca repose preset:female_small --resolution small --pose sitting -o out
  iavca repose body.k --motion walk.mot --map rajagopal --stride 2 -o out
  iavca repose preset:male_average --set hip_flexion_r=90 --set knee_angle_r=-100 -o out
A .mot is read in the units its header states (inDegrees=yes|no; radians when it says nothing).""",
    "batch": """\
examples:
  iavca batch --example > plan.toml
  iavca batch plan.toml -o batch --workers 2""",
    "segment": """\
examples:
  iavca segment preset:male_average -o parts.k --png parts.png""",
    "avatar make": """\
examples:
  iavca avatar make --preset female_small --resolution small -o a.vtu
  iavca avatar make --sex male --height-m 1.82 --mass-kg 90 -o body.k""",
    "skeleton scale": """\
examples:
  iavca skeleton scale preset:female_small -o female_small.osim""",
    "skeleton coordinates": """\
examples:
  iavca skeleton coordinates
  iavca skeleton coordinates --osim LaiUhlrich2022_scaled.osim --json
Rotations in degrees, translations in metres: the units iavca repose --set takes.""",
}


def epilog(command: str, *, legend: bool = False) -> dict:
    """The ``add_parser`` keywords that end ``command``'s help with its examples (and the table legend)."""
    text = EXAMPLES[command] + ("\n\n" + COLUMN_LEGEND if legend else "")
    return {"epilog": text, "formatter_class": argparse.RawDescriptionHelpFormatter}
