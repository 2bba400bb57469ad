"""Host-mesh transfer, after the fit: carry a host mesh's deformation into embedded (slave) meshes and points.

A slave's points get material coordinates (e, ξ) in the reference host once (:mod:`.build`, :mod:`.embedded`);
every slave parameter is then one fixed sparse combination of the deformed host's parameters, exact to third
order (:mod:`.derivatives`, :mod:`.slaves`, :mod:`.matrix`, :mod:`.sparse`; docs/design.md, "Host-mesh
transfer"). Imports torch and numpy only.
"""

from .build import embed, embed_many
from .derivatives import (
           DERIV_MULTI,
           HostDerivatives,
           PhiDerivatives,
           deformation_derivatives,
           host_derivatives,
)
from .embedded import Embedded, EmbeddedSet
from .slaves import Slave as Slave
from .slaves import TriangleSurface

__all__ = ["DERIV_MULTI", "Embedded", "EmbeddedSet", "HostDerivatives", "PhiDerivatives", "TriangleSurface",
           "deformation_derivatives", "embed", "embed_many", "host_derivatives"]
