"""`harvestd bench`: every planner on simulated scenes, checked against the ground truth (the paper's Table 1)."""
