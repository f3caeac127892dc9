"""The shared metrics on small examples computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scnet_sfm import metrics
from scnet_sfm.epipolar import relative_pose_errors, rotation_from_axis_angle

# --------------------------------------------------------------------------- pose


def test_pose_error_is_the_larger_of_rotation_and_translation():
    assert metrics.pose_error(3.0, 7.0) == 7.0
    assert metrics.pose_error(9.0, 2.0) == 9.0
    assert math.isinf(metrics.pose_error(math.inf, 1.0))


def test_relative_pose_errors_known_rotation_and_translation():
    rotation = rotation_from_axis_angle(np.radians([0.0, 3.0, 0.0]))
    translation = np.array([1.0, 0.0, 0.0])
    r_err, t_err = relative_pose_errors(rotation, -translation, np.eye(3), translation)
    assert r_err == pytest.approx(3.0)
    assert t_err == pytest.approx(0.0, abs=1e-6)  # direction sign is ignored
    _, t_err = relative_pose_errors(np.eye(3), [0, 0, 2.0], np.eye(3), translation)
    assert t_err == pytest.approx(90.0)
    # 45 degrees between the directions, whatever their lengths.
    _, t_err = relative_pose_errors(np.eye(3), [3.0, 3.0, 0], np.eye(3), translation)
    assert t_err == pytest.approx(45.0)


def test_median_pose_error():
    assert metrics.median_pose_error([1.0, 9.0, 4.0]) == 4.0
    assert metrics.median_pose_error([1.0, math.inf, math.inf]) == math.inf
    assert metrics.median_pose_error([]) == math.inf


def test_auc_of_perfect_poses_is_1():
    assert metrics.pose_auc([0.0] * 10, [5, 10, 20]) == pytest.approx([1, 1, 1])


def test_auc_known_values():
    # Recall rises linearly from 0 at 0 deg to 1 at 5 deg, then stays: area 2.5 + 5 over 10.
    assert metrics.pose_auc([5.0], [10.0]) == pytest.approx([0.75])
    # Half the pairs at 2 deg: recall 0.5 from 2 deg on, area (0.5 * 2 / 2 + 0.5 * 3) / 5.
    assert metrics.pose_auc([2.0, 30.0], [5.0]) == pytest.approx([0.4])
    # Failures (infinite errors) count in the denominator.
    assert metrics.pose_auc([0.0, math.inf], [5.0]) == pytest.approx([0.5])
    assert metrics.pose_auc([], [5.0]) == [0.0]


def test_map_is_oanets_mean_over_5_degree_bins():
    errors = [1.0, 7.0, 12.0, math.inf]
    # mAP@5: fraction < 5; mAP@20: mean of the fractions < 5, 10, 15, 20.
    assert metrics.mean_average_precision(errors, [5, 20]) == pytest.approx([0.25, 0.5625])
    # A bin edge itself is not below it: 5 degrees is not < 5.
    assert metrics.mean_average_precision([5.0, 10.0], [5, 10, 15]) == pytest.approx(
        [0.0, 0.25, 0.5]
    )
    assert metrics.mean_average_precision([], [5]) == [0.0]


# --------------------------------------------------------------------------- inliers


def test_inlier_counts_of_one_pair_and_of_a_padded_batch():
    predicted = np.array([True, True, False, True])
    labels = np.array([True, False, True, True])
    assert metrics.inlier_counts(predicted, labels).tolist() == [2, 3, 3]
    batch = metrics.inlier_counts(np.stack([predicted, ~predicted]), np.stack([labels, labels]))
    assert batch.tolist() == [[2, 3, 3], [1, 1, 3]]
    # One pair under several thresholds: the prediction broadcasts against the labels.
    logits = np.array([2.0, 0.5, -1.0, 1.0])
    counts = metrics.inlier_counts(logits > np.array([[0.0], [1.5]]), labels)
    assert counts.tolist() == [[2, 3, 3], [1, 1, 3]]


def test_precision_and_recall_are_zero_where_undefined():
    precision, recall = metrics.precision_recall(np.array([[2, 4, 8], [0, 0, 5], [0, 3, 0]]))
    assert precision.tolist() == [0.5, 0.0, 0.0]
    assert recall.tolist() == [0.25, 0.0, 0.0]


def test_f_score():
    assert metrics.f_score(0.5, 0.25) == pytest.approx(1 / 3)
    assert metrics.f_score(0.0, 0.0) == 0.0
    assert metrics.f_score([1.0, 0.0], [1.0, 0.0]).tolist() == [1.0, 0.0]


def test_the_two_f_scores_differ():
    # Pair 1: P 1, R 0.2 (F 1/3); pair 2: P 0.2, R 1 (F 1/3).
    precision, recall = [1.0, 0.2], [0.2, 1.0]
    # Training's validation F: F of the mean precision and recall, both 0.6.
    assert metrics.f_score_of_means(precision, recall) == pytest.approx(0.6)
    # evaluate's F: the mean of the per-pair F.
    assert metrics.mean_pair_f_score(precision, recall) == pytest.approx(1 / 3)
    assert metrics.mean_pair_f_score([], []) == metrics.f_score_of_means([], []) == 0.0


def test_mean_pair_f_score_over_pairs_and_thresholds():
    # [pairs, thresholds]: the mean runs over the pairs only.
    precision = np.array([[1.0, 0.5], [0.0, 0.5]])
    recall = np.array([[1.0, 0.5], [0.0, 1.0]])
    assert metrics.mean_pair_f_score(precision, recall) == pytest.approx([0.5, (0.5 + 2 / 3) / 2])
    assert metrics.mean_over_pairs(precision) == pytest.approx([0.5, 0.5])
    assert metrics.mean_over_pairs(np.zeros((0, 3))).tolist() == [0.0, 0.0, 0.0]
