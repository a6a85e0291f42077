"""Per-map adaptation of XFeat's descriptors (docs/decisions.md); only ``pairs`` imports without torch."""
