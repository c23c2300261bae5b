"""The bench's ground truth: whether a pick exists on the true stems, and what a trajectory did there.

Nothing here imports the planners' code (`harvestd.control`, `harvestd.vision`'s models): the arm's
kinematics, the capsules, the distances to the stems, the proofs of infeasibility and the search for
a pick are written again from the documented arm and tool (`docs/formats.md`), so that a planner's
mistake cannot also be the judge's. Tests hold the two sides against each other.
"""
