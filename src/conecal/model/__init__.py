"""The model: the scanner's geometry (section 2), the detector, markers, phantoms (sections 4-5) and their designs, and the one vocabulary of parameters."""
