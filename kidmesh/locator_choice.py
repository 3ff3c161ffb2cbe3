"""Which kidney locator centres the crop when no centre is given.

    rules    the hand rules of `kidmesh.locate` (bright, compact, plausibly sized structures)
    learned  the two-channel U-Net of `kidmesh.learned_locator` (kidney and collecting system at
             4 mm over the whole image), from its weights file: `--locator-weights`, or the
             shipped `kidmesh/assets/kidmesh_locator.pt` when installed

Both answers have `center_mm` (3,) world RAS mm, `best`, `distinct` (candidates best first, each
with `center_mm`) and `to_json()`; the reconstruction tries the distinct candidates in turn.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from foundation.errors import InputError

if TYPE_CHECKING:
    from kidmesh.volume_io import Volume

LOCATORS = ("rules", "learned")
DEFAULT_LOCATOR = "rules"


@dataclass(frozen=True)
class LocatorChoice:
    """method: one of LOCATORS; weights: the learned locator's weights file (None: the shipped one)."""

    method: str = DEFAULT_LOCATOR
    weights: Path | None = None

    def __post_init__(self) -> None:
        if self.method not in LOCATORS:
            raise InputError(f"unknown kidney locator {self.method!r}; choose one of {', '.join(LOCATORS)}")
        if self.weights is not None and self.method != "learned":
            raise InputError("--locator-weights goes with --locator learned")
        if self.weights is not None and not Path(self.weights).is_file():
            raise InputError("no such locator weights file", self.weights)

    def locate(self, volume: Volume) -> Any:
        """The kidney candidates of `volume` (`KidneyLocation` or `LearnedLocation`)."""
        # late: the command line imports this module for its choices; scipy loads only when a kidney
        # is located, torch only for the learned locator
        if self.method == "rules":
            from kidmesh.locate import locate_kidney_details

            return locate_kidney_details(volume)
        from kidmesh.learned_locator import locate_with_network

        return locate_with_network(volume, self.weights)


def locator_choice(method: str | None, weights: str | Path | None) -> LocatorChoice:
    """The choice from a command line or a configuration: None or "" mean the defaults."""
    return LocatorChoice(method or DEFAULT_LOCATOR, Path(weights) if weights else None)


def location_warnings(location: Any) -> list[str]:
    """What a user should hear about a location: the learned locator's low confidence."""
    if not getattr(location, "low_confidence", False):
        return []
    return ["the kidney locator is not sure this image shows a kidney it recognises (confidence "
            f"{location.best.confidence:.2f}); check the surface, or give the centre with --center"]
