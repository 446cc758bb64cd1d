"""Images without a calibration: render and simulate X-ray images, find, track, label and localise marker shadows."""
