"""Files: JSON formats, scan manifests, vendor readers, and safe writers (complete files or none)."""
