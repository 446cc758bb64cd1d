"""What the data can give: the Cramer-Rao bound, the paper's bounds (section 6), Monte Carlo studies, planning."""
