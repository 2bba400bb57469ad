"""The landmark vocabulary: the face model's canonical landmark names, their accepted aliases and the iBUG-68
index names (``lm00`` .. ``lm67``) that map onto them. Side is the subject's.

Plain Python, importing nothing of facemorph, so that every layer (``io``, registration, data, the face
model) can share it; how a landmark is placed is ``docs/landmarks.md``.
"""

from __future__ import annotations

__all__ = [
    "CANONICAL_NAMES",
    "EAR_LANDMARKS",
    "IBUG68_NAMES",
    "IBUG68_RIGID",
    "LANDMARK_ALIASES",
    "MODEL_LANDMARKS",
    "canonical_name",
]

#: The landmarks a face model places on its skin, in the order it lists them.
MODEL_LANDMARKS = (
    "nasion", "pronasale", "subnasale", "stomion", "menton", "cheilion_left", "cheilion_right",
    "exocanthion_left", "exocanthion_right", "endocanthion_left", "endocanthion_right",
)

#: The preauricular points (fsaverage's fiducials): canonical names too, outside a face model's region.
EAR_LANDMARKS = ("lpa", "rpa")

#: Every canonical name (lower case).
CANONICAL_NAMES = MODEL_LANDMARKS + EAR_LANDMARKS

#: iBUG-68 index names -> canonical names (0-based ``lmNN``; lm00 .. lm16 run from the subject's right).
IBUG68_NAMES = {
    "lm00": "jaw_right",
    "lm16": "jaw_left",
    "lm08": "menton",
    "lm27": "nasion",
    "lm30": "pronasale",
    "lm33": "subnasale",
    "lm36": "exocanthion_right",
    "lm39": "endocanthion_right",
    "lm42": "endocanthion_left",
    "lm45": "exocanthion_left",
    "lm48": "cheilion_right",
    "lm54": "cheilion_left",
}

#: iBUG-68 landmarks on rigid parts of the face: the nose bridge (27–30) and the inner and outer eye corners
#: (36, 39, 42, 45); the forehead above the brows is rigid too but has no landmark.
IBUG68_RIGID = ("lm27", "lm28", "lm29", "lm30", "lm36", "lm39", "lm42", "lm45")

#: Accepted aliases (lower case) -> canonical landmark names.
LANDMARK_ALIASES = {
    "n": "nasion",
    "nas": "nasion",
    "left_preauricular": "lpa",
    "right_preauricular": "rpa",
    "preauricular_left": "lpa",
    "preauricular_right": "rpa",
    "tragion_left": "lpa",
    "tragion_right": "rpa",
    "nose_tip": "pronasale",
    "prn": "pronasale",
    "sn": "subnasale",
    "mouth_centre": "stomion",
    "mouth_center": "stomion",
    "sto": "stomion",
    "chin": "menton",
    "me": "menton",
    "gnathion": "menton",
    "mouth_left": "cheilion_left",
    "mouth_right": "cheilion_right",
    "mouth_corner_left": "cheilion_left",
    "mouth_corner_right": "cheilion_right",
    "eye_outer_left": "exocanthion_left",
    "eye_outer_right": "exocanthion_right",
    "eye_inner_left": "endocanthion_left",
    "eye_inner_right": "endocanthion_right",
    "ex_left": "exocanthion_left",
    "ex_right": "exocanthion_right",
    "en_left": "endocanthion_left",
    "en_right": "endocanthion_right",
    **IBUG68_NAMES,
}


def canonical_name(name: object) -> str:
    """The canonical name of a landmark name: an alias or iBUG-68 index name mapped (case-insensitively), a
    canonical name in lower case, any other name as given (stripped).

    Example:
        >>> canonical_name("Nose_Tip"), canonical_name("LPA"), canonical_name("lm54"), canonical_name("Tragus")
        ('pronasale', 'lpa', 'cheilion_left', 'Tragus')
    """
    key = str(name).strip()
    low = key.lower()
    return LANDMARK_ALIASES.get(low, low if low in CANONICAL_NAMES else key)
