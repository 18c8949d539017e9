"""Functions run in spawned worker processes by the tests (importable by name)."""
import torch


def render_sum(mesh, cam, lights):
    import torchigd

    return float(torchigd.render(mesh, cam, {}, lights=lights, spp=2).sum())


class RenderDataset(torch.utils.data.Dataset):
    """Renders a mesh at a few translations: a dataset whose items need the Mesh in the worker."""

    def __init__(self, mesh, cam, lights):
        self.mesh, self.cam, self.lights = mesh, cam, lights

    def __len__(self):
        return 2

    def __getitem__(self, i):
        import torchigd

        return torchigd.render(self.mesh, self.cam, {"translation": torch.tensor([0.1 * i, 0.0, 0.0])},
                               lights=self.lights, spp=2)
