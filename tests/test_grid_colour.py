"""A grid's view-dependent colour (:mod:`nvos.volumes.grid`): spherical harmonics of degree 1 and 2."""

import numpy as np
import pytest
import torch

from nvos.camera import Camera, look_at
from nvos.volumes import Grid, load_volume
from nvos.volumes.grid import sh_basis, view_colour


def fibonacci_sphere(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = torch.sqrt(1 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1)


def test_the_basis_is_orthonormal_over_the_sphere_and_orthogonal_to_the_constant():
    d = fibonacci_sphere(20000)
    basis = sh_basis(d, 2)
    assert basis.shape == (20000, 8) and sh_basis(d, 1).shape == (20000, 3) and sh_basis(d, 0).shape == (20000, 0)
    gram = 4 * np.pi * basis.T @ basis / len(d)  # ∫ Y_i Y_j dω
    torch.testing.assert_close(gram, torch.eye(8, dtype=gram.dtype), atol=2e-3, rtol=0)
    assert float((4 * np.pi * basis.mean(0)).abs().max()) < 1e-3  # ∫ Y_k dω = 0: the base colour is the mean
    with pytest.raises(ValueError, match="degree must be 0, 1 or 2"):
        sh_basis(d, 3)


def slab_grid(degree: int) -> tuple[Grid, list[Camera]]:
    """An opaque slab filling the box's middle, base colour 0.4, and one coefficient per channel of each basis
    function; cameras looking at it from three directions."""
    n = 12
    density = torch.zeros(n, n, n)
    density[3:9, 3:9, 3:9] = 200.0
    k = (degree + 1) ** 2 - 1
    coefficients = torch.linspace(-0.3, 0.3, 3 * k).view(3 * k, 1, 1, 1).expand(3 * k, n, n, n)
    color = torch.cat([torch.full((3, n, n, n), 0.4), coefficients]).contiguous()
    K = np.array([[30.0, 0, 11.5], [0, 30.0, 11.5], [0, 0, 1]])
    cams = [Camera(K, *look_at(3 * np.array(c, dtype=float) / np.linalg.norm(c), np.zeros(3)), 24, 24)
            for c in ((0.2, -0.3, -1.0), (1.0, -0.5, 0.3), (-0.6, 0.8, 0.4))]
    return Grid(density, color, -np.ones(3), np.ones(3), cams[0], background=np.array([0.1, 0.2, 0.3])), cams


@pytest.mark.parametrize("degree", [1, 2])
def test_a_photo_shows_base_plus_the_harmonics_along_each_pixels_ray(degree):
    grid, cams = slab_grid(degree)
    assert grid.sh_degree == degree
    base = Grid(grid.density, grid.color[:3].contiguous(), grid.lo, grid.hi, grid.camera, background=grid.background)
    for cam in cams:
        image, opacity = grid.render(cam)
        _, directions = grid.rays(cam)
        solid = opacity.view(-1) > 0.999
        assert solid.sum() > 20
        coefficients = grid.color[3:, 6, 6, 6].view(-1, 3)  # the same in every voxel
        expected = 0.4 + sh_basis(directions[solid].double(), degree).float() @ coefficients  # (P, 3)
        torch.testing.assert_close(image.view(3, -1)[:, solid].T, expected, atol=2e-3, rtol=0)
        torch.testing.assert_close(opacity, base.render(cam)[1])  # colour channels do not change the geometry
    views = [grid.render(c)[0].view(3, -1) for c in cams]
    assert float((views[0].mean(1) - views[1].mean(1)).abs().max()) > 0.01  # the colour depends on the view


def test_view_colour_takes_3_12_or_27_channels_and_grids_say_so():
    composited = torch.rand(12, 5)
    directions = torch.nn.functional.normalize(torch.randn(5, 3), dim=1)
    torch.testing.assert_close(view_colour(composited[:3], directions), composited[:3])
    manual = composited[:3] + (composited[3:].view(3, 3, 5) * sh_basis(directions, 1).T[:, None]).sum(0)
    torch.testing.assert_close(view_colour(composited, directions * 3.0), manual)  # directions normalised
    with pytest.raises(ValueError, match="3, 12 or 27"):
        view_colour(torch.rand(6, 5), directions)
    grid, _ = slab_grid(1)
    with pytest.raises(ValueError, match="C = 3 \\(RGB\\), 12 or 27"):
        Grid(grid.density, grid.color[:6].contiguous(), grid.lo, grid.hi, grid.camera)


def test_harmonics_survive_a_file_round_trip(tmp_path):
    grid, cams = slab_grid(2)
    loaded = load_volume(grid.save(tmp_path / "sh.npz"))
    assert isinstance(loaded, Grid) and loaded.sh_degree == 2
    torch.testing.assert_close(loaded.render(cams[1])[0], grid.render(cams[1])[0])
