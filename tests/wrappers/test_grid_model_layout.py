"""The grid model's channels-last forward computes the function of the plain NCHW one: in
float64 its predictions, rewards and gradients equal those of an independent NCHW reference
(the concatenation along channels of the NCHW grid and the action planes) to 1e-10, so that
its float32 numbers differ only by the order of the convolutions' sums."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from wrappers import GridDynamicsModel


def nchw_reference(model: GridDynamicsModel, obs: torch.Tensor, actions: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's function written on contiguous NCHW tensors."""
    x = obs.permute(0, 3, 1, 2).contiguous()
    batch, _, height, width = x.shape
    planes = F.one_hot(actions, model.num_actions).to(x.dtype)[:, :, None, None]
    stacked = torch.cat([x, planes.expand(batch, model.num_actions, height, width)], dim=1)
    h = F.relu(F.conv2d(stacked.contiguous(), model.hidden.weight, model.hidden.bias, padding=1))
    logits = F.conv2d(h, model.grid_head.weight, model.grid_head.bias, padding=1)
    logits = logits + model.skip_scale[None, :, None, None] * (x - 0.5)
    reward = h.detach().reshape(batch, -1) @ model.reward_head.weight.T + model.reward_head.bias
    return torch.sigmoid(logits).permute(0, 2, 3, 1), reward.squeeze(-1)


@pytest.mark.parametrize("channels", [4, 7])
def test_channels_last_forward_is_the_nchw_function_in_float64(channels: int) -> None:
    torch.manual_seed(0)
    model = GridDynamicsModel((10, 10, channels), 5).double()
    obs = (torch.rand(64, 10, 10, channels, dtype=torch.float64) > 0.7).double()
    actions = torch.randint(0, 5, (64,))
    target = (torch.rand(64, 10, 10, channels) > 0.7).double()

    def loss_and_grads(fn):
        model.zero_grad()
        grid, reward = fn(model, obs, actions)
        loss = (grid - target).pow(2).sum((1, 2, 3)).mean() + reward.pow(2).mean()
        loss.backward()
        return grid.detach(), reward.detach(), [p.grad.clone() for p in model.parameters()]

    grid, reward, grads = loss_and_grads(GridDynamicsModel.forward)
    want_grid, want_reward, want_grads = loss_and_grads(nchw_reference)
    torch.testing.assert_close(grid, want_grid, rtol=0, atol=1e-10)
    torch.testing.assert_close(reward, want_reward, rtol=0, atol=1e-10)
    for got, want in zip(grads, want_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-10)
    assert grads[0].abs().sum() > 0  # the loss reaches the hidden layer


def test_both_convolutions_see_channels_last_inputs() -> None:
    model = GridDynamicsModel((10, 10, 4), 3)
    seen: list[bool] = []

    def record(module: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        seen.append(args[0].is_contiguous(memory_format=torch.channels_last))

    model.hidden.register_forward_pre_hook(record)
    model.grid_head.register_forward_pre_hook(record)
    model(torch.zeros(8, 10, 10, 4), torch.zeros(8, dtype=torch.long))
    assert seen == [True, True]
