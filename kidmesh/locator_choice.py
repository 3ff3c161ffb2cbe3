"""Which kidney locator centres the crop when no centre is given.

    auto     (the default) the learned locator on an image at least LEARNED_MIN_WIDTH_MM wide
             across the body (world x), when its weights are there; the hand rules otherwise. The
             learned locator was trained on whole abdomens, at least one body wide; a narrower
             image is a crop around one kidney, where the hand rules were tuned (kidmesh phantom)
    rules    the hand rules of `kidmesh.locate` (bright, compact, plausibly sized structures)
    learned  the two-channel U-Net of `kidmesh.learned_locator` (kidney and collecting system at
             4 mm over the whole image), from its weights file: `--locator-weights`, or the
             shipped `kidmesh/assets/kidmesh_locator.pt` when installed

Both answers have `center_mm` (3,) world RAS mm, `best`, `distinct` (candidates best first, each
with `center_mm`) and `to_json()`; the reconstruction tries the distinct candidates in turn.

`side` ("left" | "right", the patient's; `--side`, the patients sheet's `side` column) keeps only
the candidates on that side of the body's midline (`kidmesh.kidney_side`): with both kidneys
dilated, or a bright distractor across the body, the hydronephrotic kidney the user means.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from foundation.errors import ComputationError, InputError
from foundation.patients import SIDES
from kidmesh import SHIPPED_LOCATOR

if TYPE_CHECKING:
    from kidmesh.volume_io import Volume

LOCATORS = ("auto", "rules", "learned")
DEFAULT_LOCATOR = "auto"
#: The narrowest body of the locator's training scenes (mm, `kidmesh.synth.scene.SceneSettings`).
LEARNED_MIN_WIDTH_MM = 150.0


@dataclass(frozen=True)
class LocatorChoice:
    """method: one of LOCATORS; weights: the learned locator's weights file (None: the shipped one);
    side: the patient's side of the kidney to locate, one of SIDES (None: either)."""

    method: str = DEFAULT_LOCATOR
    weights: Path | None = None
    side: str | None = None

    def __post_init__(self) -> None:
        if self.method not in LOCATORS:
            raise InputError(f"unknown kidney locator {self.method!r}; choose one of {', '.join(LOCATORS)}")
        if self.weights is not None and self.method == "rules":
            raise InputError("--locator-weights goes with --locator learned or auto")
        if self.weights is not None and not Path(self.weights).is_file():
            raise InputError("no such locator weights file", self.weights)
        if self.side is not None and self.side not in SIDES:
            raise InputError(f"unknown side {self.side!r}; choose one of {', '.join(SIDES)} (the patient's)")

    def locate(self, volume: Volume) -> Any:
        """The kidney candidates of `volume` (`KidneyLocation` or `LearnedLocation`)."""
        # late: the command line imports this module for its choices; scipy loads only when a kidney
        # is located, torch only for the learned locator
        if self.method_for(volume) == "rules":
            from kidmesh.locate import locate_kidney_details

            location = locate_kidney_details(volume)
        else:
            from kidmesh.learned_locator import locate_with_network

            location = locate_with_network(volume, self.weights)
        return location if self.side is None else self._on_side(location, volume)

    def method_for(self, volume: Volume) -> str:
        """"rules" or "learned": the locator that runs on `volume` (see the module docstring for auto)."""
        if self.method != "auto":
            return self.method
        lo, hi = volume.bounds_mm()
        wide = float(hi[0] - lo[0]) + float(volume.spacing_mm.max()) >= LEARNED_MIN_WIDTH_MM
        return "learned" if wide and Path(self.weights or SHIPPED_LOCATOR).is_file() else "rules"

    def _on_side(self, location: Any, volume: Volume) -> Any:
        """`location` with only its candidates on `side`; ComputationError naming the image if none is."""
        from kidmesh.kidney_side import body_midline_x_mm, candidates_on_side, kidney_pair_midline_x_mm

        midline = None
        if self.method_for(volume) == "learned":
            from kidmesh.learned_locator import MIN_KIDNEY_ML

            midline = kidney_pair_midline_x_mm(location.distinct, MIN_KIDNEY_ML)
        if midline is None:
            midline = body_midline_x_mm(volume)
        kept = candidates_on_side(location.distinct or (location.best,), self.side, midline)
        if not kept:
            raise ComputationError(f"the kidney locator found nothing on the patient's {self.side} (x "
                                   f"{'<' if self.side == 'left' else '>'} {midline:.0f} mm, world RAS); check "
                                   "--side, or give the kidney's centre with --center X,Y,Z", volume.path)
        return dataclasses.replace(location, center_mm=kept[0].center_mm, best=kept[0], distinct=tuple(kept))


def locator_choice(method: str | None, weights: str | Path | None, side: str | None = None) -> LocatorChoice:
    """The choice from a command line or a configuration: None or "" mean the defaults."""
    return LocatorChoice(method or DEFAULT_LOCATOR, Path(weights) if weights else None, side or None)


#: Below this collecting-system volume (mL) in the learned locator's chosen kidney, it saw a
#: kidney but no urine-filled system (kidmesh.learned_locator.MIN_SYSTEM_ML).
NO_SYSTEM_ML = 0.5


def location_warnings(location: Any) -> list[str]:
    """What a user should hear about a location: the learned locator's low confidence, and a
    kidney it found with no urine-filled collecting system in it (an image that is not a T2
    urogram, where a reconstruction would follow whatever else is bright)."""
    warnings = []
    if getattr(location, "low_confidence", False):
        warnings.append("the kidney locator is not sure this image shows a kidney it recognises (confidence "
                        f"{location.best.confidence:.2f}); check the surface, or give the centre with --center")
    best = getattr(location, "best", None)
    if getattr(best, "kidney_mL", 0.0) > 0 and getattr(best, "system_mL", NO_SYSTEM_ML) < NO_SYSTEM_ML:
        warnings.append(f"the kidney locator found a kidney ({best.kidney_mL:.0f} mL) but no urine-filled collecting "
                        f"system in it ({best.system_mL:.2f} mL): is this a T2-weighted urogram? The surface may "
                        "follow another bright structure; check it")
    return warnings
