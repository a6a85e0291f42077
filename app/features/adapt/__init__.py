"""Per-map learned adaptation of XFeat's descriptors (``lidar-reloc train-features``; issue 5, lever 5).

Where camera poses are known in the map (the mapping run's own images, which an operator provides at ingest),
rendering the map at each camera's pose with its intrinsics gives dense ground-truth correspondences for free:
render pixel (u, v) and camera pixel (u, v) show the same map point. On such pairs a trainable copy of
XFeat's descriptor path is fine-tuned with a dense InfoNCE loss (positives: the same pixel in both images;
negatives: the other sampled pixels farther than a few px) plus a term that keeps the descriptors near the
bundled ones, so that LighterGlue (trained on those, kept unchanged) still works. The keypoint logits and the
reliability map are the bundled network's, so detection does not change. The result is exported like the
bundled model (a model folder with ``xfeat.onnx``, the bundled LighterGlue graphs and a manifest), loadable with
``XFeatBackend(model_dir=...)`` / ``get_backend("xfeat", model_dir=...)``.

Modules: pairs (numpy: camera/render pairs), model (torch: the adapted network, its loss and its export
graph), train (the loop), export (ONNX + manifest + check), cli (the command). Only pairs is importable
without torch.
"""
