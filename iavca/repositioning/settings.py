"""The quality gate's tuning: every bound and count its steps use, in one frozen record.

:func:`iavca.repositioning.pipeline.prepare` takes a :class:`GateSettings` (default: these
values); tests and benchmarks tune the gate by passing another (``dataclasses.replace``),
never by patching module constants. Why each value is what it is, with the measurements,
is in ``docs/design-notes/quality-gate.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

#: A repair pass: (element rings around what is still inverted, how far an interior soft node
#: may move in mean edge lengths, element rings around it whose skin nodes are freed, how far a
#: freed skin node may move in mean edge lengths).
SkinPass = tuple[int, float, int, float]


def _skin_passes(interior: float, skin: float) -> tuple[SkinPass, ...]:
    """The passes that free the skin of elements still inverted, wider and freer each time: the
    last lets a node pressed against another segment's bone (knee, hip at deep flexion) slide
    five edges and the skin of a fold (the front of the crotch) give way three."""
    return (
        (1, interior, 0, skin),
        (2, 2.0 * interior, 0, skin),
        (2, 3.0 * interior, 2, skin),
        (2, 5.0 * interior, 3, 3.0 * skin),
    )


def _wider_passes(last: SkinPass) -> tuple[SkinPass, ...]:
    """What the last resort leaves is worked on up to three more times from where it stopped, each
    one element ring wider, with one more ring of skin freed and one more edge of skin move."""
    rings, interior, skin_rings, skin = last
    return tuple((rings + k, interior, skin_rings + k, skin + k) for k in (1, 2, 3))


@dataclass(frozen=True)
class GateSettings:
    """The quality gate's bounds (lengths in mean edge lengths of a node at rest)."""

    # -- the repair of inverted elements (every frame) ------------------------------------------
    #: the first pass moves no node farther than this (skin and bones fixed)
    max_repair_move_edges: float = 1.0
    #: skin nodes freed by the later passes move at most this far (the skin stays near skinning's)
    max_skin_move_edges: float = 1.0
    #: free nodes within this many element rings of the inverted elements move
    repair_rings: int = 1
    #: the repair's regions grow around the elements below this scaled Jacobian; it is done when
    #: every element reaches it ...
    untangled_sj: float = 1e-3
    #: ... or this share of its rest scaled Jacobian if lower (an avatar's own sliver stays one)
    rest_sj_share: float = 0.5
    #: the first pass (skin fixed) is short: what it leaves mostly needs the skin freed
    first_pass_stages: int = 2
    first_pass_iterations: int = 100

    # -- the finishing pass (single poses) ------------------------------------------------------
    #: the interior is relaxed only when more than this share of the elements are newly below
    #: the assessor's threshold (a deeply flexed joint; walking and running gain nothing)
    relax_above_new_poor: float = 0.005
    #: a relaxation that pushed soft nodes into bone is tried again with them and this many
    #: element rings around them held
    hold_rings: int = 3
    #: at most this many such held tries, each holding what every earlier try pushed
    hold_tries: int = 2
    #: a first try whose relaxation alone pushed more soft nodes than this into bone is dropped
    #: before its repair (the repair never lifts out so many)
    unrepaired_pushed_above: int = 100
    #: where the repair after a relaxation leaves elements inverted, the nodes within this many
    #: rings of them are put back where the relaxation started and the repair runs again
    undo_rings: tuple[int, ...] = (1, 2, 3)
    #: the optimization step: L-BFGS-B iterations of the repair's solver over the elements below
    #: their aim and this many rings; no node farther than ``optimize_edges`` (male_average's
    #: standard squat: 11,250 elements below 0.2 after 150, 11,103 after 300, 11,107 after 500)
    optimize_iterations: int = 250
    optimize_rings: int = 1
    optimize_edges: float = 1.0
    #: L-BFGS-B's corrections kept there (``maxcor``; the squat's step 14.9 s with SciPy's 10,
    #: 10.5 s with 5, 11,139 and 11,138 elements below 0.2; with 3 11,159)
    optimize_memory: int = 5
    #: each element aims at the assessor's threshold, or this share of its rest scaled Jacobian
    optimize_rest_share: float = 0.9
    #: the solver's delta there: small, so that its objective is a barrier against inversion
    optimize_delta: float = 1e-6
    #: the volume restoration and the smoothing pass run at most this many times, each holding
    #: still the soft nodes they pushed into bone
    pushed_tries: int = 3
    #: the smoothing pass: sweeps, and how far a node may move (skin nodes less)
    improve_sweeps: int = 30
    improve_edges: float = 1.0
    improve_skin_edges: float = 0.25

    # -- skin-to-skin contact (every frame) -------------------------------------------------------
    #: the soft tissue within this distance (mm) of the skin nodes inside the body relaxes with
    #: the skin as an obstacle for itself (:meth:`iavca.repositioning.gate.Gate.separate_skin`;
    #: a fold's tissue gives way over a few centimetres)
    skin_contact_zone_mm: float = 40.0
    #: at most this many such relaxations, each around what the one before left inside
    skin_contact_rounds: int = 3
    #: rotation / position alternations of each (more while new contacts appear, see
    #: :mod:`iavca.repositioning.relaxation`): male_average's standard walking, 548 skin nodes
    #: overlapping, left 13 after 1 or 3 alternations, 35 after 5, 41 after 10 (the relaxation
    #: of the free skin itself makes new overlaps), 2.5 s against 4.7 s
    skin_contact_alternations: int = 1
    #: the two sides of a fold are kept this many mean edge lengths apart (~0.8 mm at standard):
    #: with 0.1 the later steps' small moves crossed them again (the standard running's 36
    #: frames: one frame left a pair crossing, 35 of 36 against 36 of 36, and 6 % slower)
    skin_contact_gap_edges: float = 0.2
    #: the smoothing pass over each relaxation's zone: sweeps (profiled on the standard
    #: running's frames: 0.23 s a relaxation with 10, 0.27 s with the finishing pass's 30)
    skin_contact_sweeps: int = 10
    #: where a relaxation parts a fold but leaves the share below 0.2 or the soft volume past
    #: what a round may (the parted tissue is squeezed: male_average's small squat lost 7.3 %
    #: of its soft volume), this many alternations of the volume restoration and the
    #: optimization follow, then the zone's smoothing (:meth:`Gate.restore_fold`; that squat:
    #: 1 left share 2.16 % and volume 0.70 %, 2 2.10 % and 0.03 %, 3 1.99 % and 0.53 %, the
    #: round's bound 2.09 % and 3 %) ...
    skin_contact_fold_rounds: int = 3
    #: ... the skin within this distance (mm) of the overlapping nodes holding still in the
    #: volume restoration and the smoothing (the volume goes back elsewhere than into the fold)
    #: and keeping its contact planes in the optimization
    skin_contact_fold_mm: float = 30.0
    #: a frame with more skin nodes overlapping than this is not relaxed for them; the skin
    #: contact's relaxation holds as many contacts (at least ``relaxation.MAX_CONTACTS``; their
    #: block of K^-1 is dense). Raised to 6,000 the standard sittings and squats are relaxed too,
    #: at a cost: male_average's sitting 4,082 overlapping -> 17 inside and 57 pairs in 93 s,
    #: female_small's squat 4,990 -> 1,022 and 450 in ~6 min (design note). A frame with more skin
    #: triangle pairs crossing than ``skin_uncross_max_pairs`` is not uncrossed (the squat's
    #: 1,608: 1,382 left, 121 nodes moved)
    skin_contact_max_nodes: int = 1000
    skin_uncross_max_pairs: int = 300
    #: up to this many skin nodes overlapping are first uncrossed node by node, and relaxed
    #: only if that leaves some: a motion's frame carried from the one before overlaps at a
    #: few nodes where the relaxation's zone costs ~0.9 s and left more than it found
    #: (male_average's standard walking, 8 -> 20) while the uncrossing took ~0.25 s
    skin_uncross_first_nodes: int = 120

    # -- the needle relocation (every frame) ---------------------------------------------------
    #: the elements below either bound (an explicit solver's time step: smallest altitude over
    #: the wave speed; 0.3 mm is ~0.2 us in soft tissue) have their soft nodes relocated
    #: (:func:`iavca.mesh.relocate.relocate_needles`), each at most ``needle_move_mm`` far
    needle_altitude_mm: float = 0.3
    needle_dihedral_deg: float = 2.0
    needle_move_mm: float = 1.0
    #: the relocation aims this share above both bounds, so that what it lifts clears them
    #: (aimed at the bounds themselves, a standard sitting kept one element at 0.299 mm)
    needle_aim_margin: float = 0.1

    @property
    def first_pass(self) -> dict[str, int]:
        """The first repair pass's solver arguments (``stages``, ``iterations``)."""
        return {"stages": self.first_pass_stages, "iterations": self.first_pass_iterations}

    @property
    def skin_passes(self) -> tuple[SkinPass, ...]:
        """The passes that free the skin nodes of elements still inverted (:data:`SkinPass`)."""
        return _skin_passes(self.max_repair_move_edges, self.max_skin_move_edges)

    @property
    def wider_passes(self) -> tuple[SkinPass, ...]:
        """The last resort again, wider (:func:`_wider_passes` of the last skin pass)."""
        return _wider_passes(self.skin_passes[-1])
