"""Configuration of the Online Visual Vocabulary (`keyplaces.vocab`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel


class VocabularyConfig(StrictModel):
    """Options of `OnlineVocabulary` (Murphy & Sibley III-A, after Nicosevici & Garcia's OVV).

    There is no "number of words": the Fisher criterion decides which clusters merge.

    kind "kmeans" is the static baseline (`KMeansVocabulary`, for benchmarks): `kmeans_words`
    centres learned offline, either read from `kmeans_vocabulary_file` or trained on the front
    end's descriptors of a different synthetic world (`kmeans_training_world_seed`); the OVV
    options are then unused.
    """

    kind: Literal["ovv", "kmeans"] = Field("ovv", description="online visual vocabulary (the paper) or the static "
                                          "k-means baseline")
    kmeans_words: int = Field(2000, ge=2, description="kmeans: number of words (centres)")
    kmeans_training_world_seed: int = Field(
        1000, description="kmeans: seed of the synthetic world whose frames the vocabulary is trained on")
    kmeans_training_frames: int = Field(200, ge=1, description="kmeans: frames of the training world")
    kmeans_training_width: int = Field(320, ge=32, description="kmeans: training world image width, pixels")
    kmeans_training_height: int = Field(240, ge=32, description="kmeans: training world image height, pixels")
    kmeans_vocabulary_file: str | None = Field(
        None, description="kmeans: a saved KMeansVocabulary (.npz) used instead of training one")

    projection_dims: int = Field(
        32, ge=0, description="PCA dimensions of the indexing / merge-candidate space; 0 = no projection"
    )
    merge_neighbours: int = Field(8, ge=1, description="nearest words of each word offered as merge candidates")
    root_visit_ratio: float = Field(
        1.05, ge=1.0, description="visit the words whose root is within this factor of the nearest root's distance"
    )
    max_visited_words: int = Field(3, ge=1, description="at most this many words are visited per feature")
    match_sigma: float = Field(
        3.0, gt=0.0, description="a feature matches when within this many std of its word along every PCA axis"
    )
    match_dims: int = Field(
        16, ge=1, description="leading PCA axes on which the match test is made (see keyplaces.vocab.index.match_limits)"
    )
    match_reference: Literal["word", "leaf"] = Field(
        "word", description="what a feature's match is judged against: its word's spread plus the observation "
                            "noise (word), or its nearest leaf's observation noise (leaf; does not widen as words "
                            "merge, see keyplaces.vocab.index.leaf_match_limits)")
    min_std_orb: float = Field(0.2, gt=0.0, description="floor of a bit's standard deviation (ORB bits are 0/1)")
    min_std_sift: float = Field(2.0, gt=0.0, description="floor of a SIFT dimension's standard deviation")
    match_rate_threshold: float = Field(0.9, gt=0.0, le=1.0, description="update when the match rate falls below")
    match_window_frames: int = Field(10, ge=1, description="frames over which the match success rate is measured")
    min_frames_between_updates: int = Field(10, ge=1, description="frames indexed between two automatic updates")
    min_tracks_per_update: int = Field(50, ge=1, description="gathered tracks an automatic update needs")
    max_pending_tracks: int = Field(
        3000, ge=2, description="at most this many gathered tracks are kept, the most recent: bounds memory while "
                                "the match rate stays high, and the cost of the next update")
    min_track_length: int = Field(2, ge=2, description="shorter feature tracks do not become elementary clusters")
    prune_idle_updates: int = Field(5, ge=1, description="a word unseen for this many updates may be pruned")
    prune_max_observations: int = Field(4, ge=0, description="only words of at most this many descriptors are pruned")
    auto_update: bool = Field(True, description="index_frame updates the vocabulary itself when triggered")
    max_pca_samples: int = Field(20000, ge=100, description="leaf means sampled to fit the projection")
    gamma_transitions: bool = Field(
        False, description="Γ also moves the share of an old word's mass that re-quantising the update's own "
                           "observations moves to the new leaves' words (False: the merge map alone). Off by "
                           "default until the topic and place stages are checked with it: it lifts synthetic "
                           "frame-to-frame retrieval (benchmarks/vocab.py) but changes the key-places of "
                           "tests/test_map_state.py's short reference run (1 instead of 2)")
