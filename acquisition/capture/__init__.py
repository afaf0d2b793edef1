"""The scanner: rig files and devices opened together, the scan plan, the frame order, and
the resumable run that writes a format-v1 scan (ACQUISITION.md)."""
