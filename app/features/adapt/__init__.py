"""Per-map adaptation of XFeat's descriptors on camera/render pairs (design: docs/decisions.md).

Only ``pairs`` imports without torch.
"""
