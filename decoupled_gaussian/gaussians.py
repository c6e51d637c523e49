"""The Gaussian scene representation shared by every stage."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .sh import degree_from_coeffs, rotate_sh


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[N, 3, 3]`` from quaternions ``q [N, 4]`` (wxyz, normalised here)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Quaternions ``[N, 4]`` (wxyz, w ≥ 0) from rotation matrices ``r [N, 3, 3]``.

    Uses the largest-pivot branch per matrix, so it is stable for every rotation.
    """
    m = r.reshape(-1, 3, 3)
    t = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = torch.stack(
        [
            torch.stack([1 + t, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                         m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
            torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0],
                         1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
            torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0],
                         m[:, 1, 2] + m[:, 2, 1], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
        ],
        dim=1,
    )  # [N, 4 branches, 4]
    pivots = torch.stack([t, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1).argmax(-1)
    q = cands[torch.arange(m.shape[0]), pivots]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(r.shape[:-2] + (4,))


@dataclass
class GaussianCloud:
    """3DGS parameters in their raw (pre-activation) form, as 3DGS stores and optimises them.

    ``extras`` holds optional per-Gaussian channels (affinity features, labels,
    normals); each is ``[N, ...]`` and follows the Gaussians through
    subset/concat/transform (vector channels named in ``ROTATING_EXTRAS`` rotate).
    """

    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4] wxyz, not necessarily normalised
    log_scales: torch.Tensor  # [N, 3]
    opacity_logits: torch.Tensor  # [N]
    sh: torch.Tensor  # [N, K, 3], K = (degree+1)^2, index 0 is DC
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    ROTATING_EXTRAS = ("normals",)

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expected = {
            "means": (n, 3),
            "quats": (n, 4),
            "log_scales": (n, 3),
            "opacity_logits": (n,),
        }
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"GaussianCloud.{name} has shape {tuple(getattr(self, name).shape)}, expected {shape}")
        if self.sh.dim() != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"GaussianCloud.sh has shape {tuple(self.sh.shape)}, expected ({n}, K, 3)")
        degree_from_coeffs(self.sh.shape[1])
        for name, value in self.extras.items():
            if value.shape[0] != n:
                raise ValueError(f"GaussianCloud extra '{name}' has {value.shape[0]} rows, expected {n}")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return degree_from_coeffs(self.sh.shape[1])

    @property
    def scales(self) -> torch.Tensor:
        """Activated scales ``[N, 3]`` (exp of the stored log-scales)."""
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        """Activated opacities ``[N]`` (sigmoid of the stored logits)."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def rotations(self) -> torch.Tensor:
        """Rotation matrices ``[N, 3, 3]`` of the normalised quaternions."""
        return quat_to_rotmat(self.quats)

    @property
    def covariances(self) -> torch.Tensor:
        """World covariances ``Σ = R S Sᵀ Rᵀ`` ``[N, 3, 3]``."""
        rs = self.rotations * self.scales[:, None, :]
        return rs @ rs.transpose(-1, -2)

    @property
    def device(self) -> torch.device:
        return self.means.device

    def to(self, device: torch.device | str) -> "GaussianCloud":
        return self._map(lambda t: t.to(device))

    def detach(self) -> "GaussianCloud":
        return self._map(lambda t: t.detach())

    def _map(self, fn) -> "GaussianCloud":
        return GaussianCloud(
            fn(self.means), fn(self.quats), fn(self.log_scales), fn(self.opacity_logits), fn(self.sh),
            {k: fn(v) for k, v in self.extras.items()},
        )

    def without_extras(self) -> "GaussianCloud":
        """The same Gaussians with no extra channels: what is rendered and written per frame, and what a cloud
        from another source concatenates with (:meth:`concat` needs the same channels on every cloud)."""
        return GaussianCloud(self.means, self.quats, self.log_scales, self.opacity_logits, self.sh)

    def subset(self, index: torch.Tensor) -> "GaussianCloud":
        """The Gaussians selected by a boolean mask or an index tensor."""
        return self._map(lambda t: t[index])

    @staticmethod
    def concat(clouds: list["GaussianCloud"]) -> "GaussianCloud":
        """One cloud from several; SH is padded with zeros to the highest degree, extras must match."""
        if not clouds:
            raise ValueError("GaussianCloud.concat needs at least one cloud")
        k = max(c.sh.shape[1] for c in clouds)
        names = set(clouds[0].extras)
        if any(set(c.extras) != names for c in clouds):
            raise ValueError("GaussianCloud.concat: all clouds need the same extra channels")
        sh = [torch.nn.functional.pad(c.sh, (0, 0, 0, k - c.sh.shape[1])) for c in clouds]
        return GaussianCloud(
            torch.cat([c.means for c in clouds]),
            torch.cat([c.quats for c in clouds]),
            torch.cat([c.log_scales for c in clouds]),
            torch.cat([c.opacity_logits for c in clouds]),
            torch.cat(sh),
            {n: torch.cat([c.extras[n] for c in clouds]) for n in names},
        )

    def transform(self, rotation: torch.Tensor, translation: torch.Tensor | None = None,
                  scale: float = 1.0) -> "GaussianCloud":
        """Apply x ↦ s·R·x + t: means move, covariances become s²·R Σ Rᵀ, SH rotate by R.

        Used to align gravity (paper §4.3), to insert objects into other scenes,
        and to undo the simulator's normalisation.
        """
        rot = rotation.to(self.means)
        t = (torch.zeros(3, dtype=self.means.dtype, device=self.device) if translation is None
             else translation.to(self.means))
        means = scale * self.means @ rot.T + t
        new_rot = rot[None] @ self.rotations
        quats = rotmat_to_quat(new_rot)
        log_scales = self.log_scales + torch.log(torch.tensor(float(scale), dtype=self.log_scales.dtype))
        extras = {k: (v @ rot.T if k in self.ROTATING_EXTRAS else v.clone()) for k, v in self.extras.items()}
        return GaussianCloud(means, quats, log_scales, self.opacity_logits.clone(), rotate_sh(self.sh, rot), extras)
