"""For people: figures, the shared report (HTML, PNG, PDF), calibration history, the adjustment guide."""
