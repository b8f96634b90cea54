"""Exact information maps over the sensor's states."""

from onboard.infomaps.maps import (
    BearingFisherInformation,
    BearingMutualInformation,
    ExactMaps,
    FovMutualInformation,
    RssiMutualInformation,
    as_distribution,
    binary_entropy,
)

__all__ = [
    "BearingFisherInformation",
    "BearingMutualInformation",
    "ExactMaps",
    "FovMutualInformation",
    "RssiMutualInformation",
    "as_distribution",
    "binary_entropy",
]
