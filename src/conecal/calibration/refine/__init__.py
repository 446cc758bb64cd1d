"""The refinement: the joint model, the fit, its result, and section 8's per-view poses."""
