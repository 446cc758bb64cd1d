"""Geometry from measurements: the paper's analytic method, the analytic start, the least-squares refinement, and scans to measurements."""
