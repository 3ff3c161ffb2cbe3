"""The tissue classes of a synthetic scene: one uint8 label each, with the kind of signal it has.

A label volume stores the index of `LABELS`; 0 is air outside the body. `KIND` groups labels
whose intensities are drawn from the same range by `kidmesh.synth.appearance` (fluids are bright
on T2-weighted MRU on average, but every fluid can be as bright as urine). `URINE` is the
collecting system being reconstructed; `KIDNEY` (with its urine) is what the locator finds.
"""
from __future__ import annotations

LABELS: tuple[str, ...] = (
    "air",                      # 0: outside the body
    "urine",                    # 1: the collecting system being reconstructed (target)
    "urine_contralateral",      # 2: the other kidney's collecting system
    "parenchyma",               # 3: the kidney around the target system
    "parenchyma_contralateral", # 4
    "renal_sinus_fat",          # 5
    "subcutaneous_fat",         # 6
    "visceral_fat",             # 7: retroperitoneal and perirenal fat
    "muscle",                   # 8: abdominal wall, psoas, paraspinal muscles, arms
    "liver",                    # 9
    "spleen",                   # 10
    "gallbladder",              # 11: fluid
    "stomach",                  # 12: fluid contents
    "bowel_wall",               # 13
    "bowel_fluid",              # 14
    "bowel_gas",                # 15
    "csf",                      # 16: spinal canal
    "bone",                     # 17: vertebral bodies and ribs (marrow)
    "blood",                    # 18: aorta, vena cava, renal vessels (flow void or bright)
    "cyst",                     # 19: renal cysts, beside or touching the system
    "soft_tissue",              # 20: everything else inside the body
)
INDEX = {name: k for k, name in enumerate(LABELS)}

URINE = INDEX["urine"]
#: labels that make up a kidney (parenchyma, sinus fat, collecting system) for the locator
KIDNEY = (INDEX["urine"], INDEX["parenchyma"], INDEX["renal_sinus_fat"])
KIDNEY_CONTRALATERAL = (INDEX["urine_contralateral"], INDEX["parenchyma_contralateral"])

KIND: dict[str, tuple[str, ...]] = {
    "air": ("air", "bowel_gas"),
    "fluid": ("urine", "urine_contralateral", "gallbladder", "stomach", "bowel_fluid", "csf", "cyst"),
    "fat": ("renal_sinus_fat", "subcutaneous_fat", "visceral_fat"),
    "tissue": ("parenchyma", "parenchyma_contralateral", "muscle", "liver", "spleen", "bowel_wall",
               "soft_tissue"),
    "bone": ("bone",),
    "blood": ("blood",),
}
KIND_OF = {name: kind for kind, names in KIND.items() for name in names}
