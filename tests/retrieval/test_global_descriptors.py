"""VLAD and mean pooling: invariances and the behaviour that retrieval relies on."""

import numpy as np
import pytest
from scipy import sparse

from app.config import RetrievalConfig
from app.errors import MapDatabaseError
from app.retrieval.descriptors import (
    GlobalEncoder,
    build_encoder,
    normalize_local_descriptors,
    train_pca,
    train_vocabulary,
)

CONFIG = RetrievalConfig(vocabulary_size=8, kmeans_iterations=10)


@pytest.fixture(scope="module")
def clustered():
    """400 descriptors around 8 well-separated centres in 16-d: (descriptors, labels, centres)."""
    rng = np.random.default_rng(0)
    centres = normalize_local_descriptors(rng.normal(size=(8, 16)))
    labels = np.repeat(np.arange(8), 50)
    return normalize_local_descriptors(centres[labels] + 0.05 * rng.normal(size=(400, 16))), labels, centres


@pytest.fixture(scope="module")
def clustered_descriptors(clustered):
    return clustered[0], clustered[1]


@pytest.fixture(scope="module")
def vlad(clustered):
    """VLAD over the true centres, so that these tests do not depend on k-means' luck."""
    return GlobalEncoder("vlad", 16, clustered[2].astype(np.float32))


def quantization_error(descriptors, words):
    return float(np.min(((descriptors[:, None] - words[None]) ** 2).sum(axis=2), axis=1).sum())


def test_vocabulary_beats_random_words_and_has_the_configured_size(clustered_descriptors):
    descriptors, _ = clustered_descriptors
    words = train_vocabulary(descriptors, CONFIG)
    assert words.shape == (8, 16) and words.dtype == np.float32
    rng = np.random.default_rng(5)
    random_errors = [
        quantization_error(descriptors, descriptors[rng.choice(400, 8, replace=False)]) for _ in range(5)
    ]
    assert quantization_error(descriptors, words) < min(random_errors)
    assert train_vocabulary(descriptors[:5], CONFIG).shape == (5, 16)  # capped by the data


def test_vlad_is_unit_norm_and_invariant_to_order_and_duplication(vlad, clustered_descriptors):
    descriptors, _ = clustered_descriptors
    subset = descriptors[::3]
    a = vlad.encode_one(subset)
    permuted = vlad.encode_one(subset[np.random.default_rng(1).permutation(len(subset))])
    doubled = vlad.encode_one(np.concatenate([subset, subset]))
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(a, permuted, atol=1e-5)
    np.testing.assert_allclose(a, doubled, atol=1e-5)  # intra-normalization removes the count


def test_vlad_similarity_orders_overlapping_sets_before_unrelated_ones(vlad, clustered_descriptors):
    descriptors, labels = clustered_descriptors
    # The query sees two thirds of place A's features again, slightly perturbed.
    place_a = descriptors[labels < 4]
    noise = 0.01 * np.random.default_rng(2).normal(size=place_a.shape)
    seen_again = normalize_local_descriptors(place_a + noise)[np.arange(len(place_a)) % 3 != 0]
    query = vlad.encode_one(seen_again)
    same_place = vlad.encode_one(place_a)
    other_place = vlad.encode_one(descriptors[labels >= 4])
    assert query @ same_place > 0.5
    assert query @ other_place == pytest.approx(0.0, abs=1e-6)  # no shared word: orthogonal blocks


def test_vlad_groups_by_membership_and_empty_groups_are_zero(vlad, clustered_descriptors):
    descriptors, _ = clustered_descriptors
    membership = sparse.csr_matrix(
        np.stack([np.r_[np.ones(200), np.zeros(200)], np.zeros(400), np.ones(400)]).astype(np.float32)
    )
    encoded = vlad.encode(descriptors, membership)
    np.testing.assert_allclose(encoded[0], vlad.encode_one(descriptors[:200]), atol=1e-5)
    np.testing.assert_array_equal(encoded[1], 0.0)
    np.testing.assert_allclose(encoded[2], vlad.encode_one(descriptors), atol=1e-5)


def test_power_normalization_flattens_bursts(clustered_descriptors):
    descriptors, _ = clustered_descriptors
    words = train_vocabulary(descriptors, CONFIG)
    plain = GlobalEncoder("vlad", 16, words, power_norm_alpha=1.0).encode_one(descriptors[:60])
    powered = GlobalEncoder("vlad", 16, words, power_norm_alpha=0.5).encode_one(descriptors[:60])
    assert np.abs(powered).max() < np.abs(plain).max()


def test_mean_pooling_and_pca(clustered_descriptors):
    descriptors, labels = clustered_descriptors
    mean = build_encoder("mean", CONFIG, descriptors)
    assert mean.dim == 16
    a = mean.encode_one(descriptors[labels == 0])
    assert a @ normalize_local_descriptors(descriptors[labels == 0].mean(axis=0, keepdims=True))[
        0
    ] == pytest.approx(1.0)
    membership = sparse.csr_matrix(np.eye(400, dtype=np.float32)[:64])
    pca = train_pca(mean.encode(descriptors, membership), 4)
    mean.pca = pca
    encoded = mean.encode(descriptors, membership)
    assert encoded.shape == (64, 4)
    np.testing.assert_allclose(np.linalg.norm(encoded, axis=1), 1.0, atol=1e-5)


def test_binary_descriptors_become_sign_vectors():
    packed = np.array([[0b10000000, 0]], np.uint8)
    unit = normalize_local_descriptors(packed)
    assert unit.shape == (1, 16)
    assert unit[0, 0] > 0 and np.all(unit[0, 1:] < 0)


def test_unknown_descriptor_and_empty_training_are_typed_errors():
    with pytest.raises(MapDatabaseError):
        GlobalEncoder("netvlad", 16)
    with pytest.raises(MapDatabaseError):
        train_vocabulary(np.zeros((0, 16), np.float32), CONFIG)
