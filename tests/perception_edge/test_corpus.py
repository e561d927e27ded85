"""perception_edge/corpus.py: the realistic corpus is seeded, in its specified ranges, and its truth is right."""

from __future__ import annotations

import numpy as np
import pytest

from perception_edge.apriltag import AprilTag3
from perception_edge.corpus import CorpusGenerator, CorpusSpec, score

SPEC = CorpusSpec(images=16)


@pytest.fixture(scope="module")
def corpus():
    return CorpusGenerator(SPEC).generate()


def test_same_seed_same_images_other_seed_other_images(corpus):
    again = CorpusGenerator(SPEC).image(3)
    assert np.array_equal(again.image, corpus[3].image)
    assert [t.tag_id for t in again.tags] == [t.tag_id for t in corpus[3].tags]
    other = CorpusGenerator(CorpusSpec(images=16, seed=SPEC.seed + 1)).image(3)
    assert not np.array_equal(other.image, corpus[3].image)


def test_tags_and_conditions_span_the_specified_ranges(corpus):
    sides = np.array([t.side_px for c in corpus for t in c.tags])
    tilts = np.array([t.tilt_deg for c in corpus for t in c.tags])
    assert sides.min() >= 12.0 and sides.max() <= 60.0
    assert sides.min() < 14.0 and sides.max() > 50.0  # both ends are really there
    assert tilts.max() <= 70.0 and tilts.max() > 60.0
    ids = [t.tag_id for c in corpus for t in c.tags]
    assert ids.count(0) > 0.2 * len(ids)  # repeated ids
    assert any([t.tag_id for t in c.tags].count(0) >= 2 for c in corpus)
    q = [c.conditions["jpeg_quality"] for c in corpus]
    assert 50 <= min(q) and max(q) <= 90 and max(q) - min(q) > 20
    for key in ("defocus_px", "motion_px"):
        blurs = [c.conditions[key] for c in corpus if c.conditions[key] > 0]
        assert blurs and 0.5 <= min(blurs) and max(blurs) <= 2.0
    assert all(c.image.dtype == np.uint8 and c.image.shape == (600, 800) for c in corpus)
    for c in corpus:  # every tag fully in the image
        for t in c.tags:
            assert (
                np.all(t.corners >= 0) and np.all(t.corners[:, 0] <= 799) and np.all(t.corners[:, 1] <= 599)
            )


def test_light_gradient_and_contrast_are_in_the_images(corpus):
    # the mean brightness of the left and right (top and bottom) thirds differ: gradient + vignetting
    diffs = []
    for c in corpus:
        img = c.image.astype(float)
        diffs.append(
            abs(img[:, :266].mean() - img[:, -266:].mean()) + abs(img[:200].mean() - img[-200:].mean())
        )
    assert np.median(diffs) > 8.0


def test_truth_matches_an_independent_detector(corpus):
    # the AprilTag 3 library's own corners (its convention converted) agree with the truth: the truth,
    # the supersampled render and the pixel-centre convention are consistent
    ref = AprilTag3()
    scores = [score(c, ref.detect_quads(c.image)) for c in corpus]
    errors = np.array([e for s in scores for e in s.corner_errors])
    assert np.median(errors) < 0.15
    assert sum(s.false_positives for s in scores) == 0
    big = [(t.side_px, s) for c, s in zip(corpus, scores, strict=True) for t in c.tags if t.side_px >= 30]
    assert big  # every tag of 30 px or more is found by the library
    found_big = sum(1 for c, s in zip(corpus, scores, strict=True) for x in s.found_sides if x >= 30)
    assert found_big == len(big)


def test_score_matches_repeated_ids_by_position(corpus):
    c = next(c for c in corpus if [t.tag_id for t in c.tags].count(0) >= 2)
    zeros = [t for t in c.tags if t.tag_id == 0]
    s = score(c, [(0, t.corners + 0.1) for t in zeros])
    assert s.found == len(zeros) and s.false_positives == 0
    assert np.allclose(s.corner_errors, np.hypot(0.1, 0.1))
    # one detection cannot count for two tags, and a wrong id is a false positive
    s = score(c, [(0, zeros[0].corners), (0, zeros[0].corners), (7, zeros[1].corners)])
    assert s.found == 1 and s.false_positives == 2
