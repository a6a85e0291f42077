"""Test doubles shared by the retrieval tests."""


class FixedFeatures:
    """Feature extractor double for retrieval tests: returns the query's known features for any image."""

    name = "fixed"
    descriptor_dim = 32

    def __init__(self, features):
        self.features = features

    def extract(self, image, max_keypoints=2048):  # noqa: ARG002 (FeatureBackend protocol)
        return self.features

    extract_map = extract
