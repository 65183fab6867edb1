"""Default dynamics models ``(r̂, T̂)`` for POME, built from the observation space.

Every model here is a ``torch.nn.Module`` whose ``forward(obs, actions)`` takes observations
as a float tensor in the observation's own units (0..255 for uint8 frames, 0/1 for boolean
grids) and returns ``(next_obs_pred, reward_pred)``: ``T̂(s_t, a_t)`` in the same units and
layout as the observations, and ``r̂(s_t, a_t)`` of shape ``(B,)``.

The layouts each default model takes (one observation; a batch adds a leading ``B``):

=============================  ===========================================================
model                          observations
=============================  ===========================================================
:class:`FrameDynamicsModel`    uint8 frame stacks, channels first ``(C, H, W)`` (ale-py,
                               ``layout="CHW"``) or channels last ``(H, W, C)`` (SB3's
                               ``VecFrameStack``, ``layout="HWC"``)
:class:`GridDynamicsModel`     binary grids, channels last ``(H, W, C)`` (MinAtar)
:class:`VectorDynamicsModel`   flat vectors ``(D,)``
=============================  ===========================================================

The paper ("Implementation Details") fits the transition of Atari frames with "a
convolutional neural network with one hidden layer": frames scaled to ``[0, 1]``, the one-hot
action concatenated to them as input planes, a sigmoid output, and a squared error against
the scaled next frames. :class:`FrameDynamicsModel` is that network; :class:`GridDynamicsModel`
is the same idea for MinAtar's ``10×10×C`` boolean grids and :class:`VectorDynamicsModel` a
small MLP for flat vector observations such as CartPole.

:func:`build_dynamics_model` picks one for a pair of spaces and raises ``ValueError`` for
spaces none of them handles: pass a ``dynamics_model`` of your own then.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from wrappers.choices import FRAME_PREDICTIONS
from wrappers.pome_core import _check_bool
from wrappers.tensor_layout import convolution_input

__all__ = [
    "FrameDynamicsModel",
    "GridDynamicsModel",
    "SubPixelUpsample",
    "VectorDynamicsModel",
    "build_dynamics_model",
    "detached_features",
    "observation_scale",
]


def observation_scale(space: spaces.Space) -> float:
    """The factor that maps observations to ``[0, 1]`` for the transition loss ``L_T``.

    255 for ``uint8`` image spaces (the paper scales frames to ``[0, 1]``), 1 otherwise.
    """
    if isinstance(space, spaces.Box) and space.dtype == np.uint8:
        return 255.0
    return 1.0


def detached_features(h: torch.Tensor) -> torch.Tensor:
    """The transition network's hidden features as the reward head's input, without gradient.

    The paper's unified objective carries ``c_T·L_T`` for the model and says that learning the
    state dynamics matters more than learning the rewards; it does not say how ``r̂`` is
    built. A reward head on the transition's hidden layer that passed its gradient back would
    let ``L_r`` shape that layer (with ``L_T`` a per-pixel mean it did so almost alone). Here
    ``L_r`` trains only the head: the hidden layer is the transition's, and ``r̂`` reads it.
    """
    return h.detach().flatten(1)


_WORDS = {2: torch.int16, 4: torch.int32, 8: torch.int64}
"""Integer dtypes by size in bytes, to move runs of small elements as one word each."""


class SubPixelUpsample(nn.Module):
    """A transposed convolution ``(in → out, kernel m·s, stride s)`` as conv + pixel shuffle.

    ``ConvTranspose2d(k = m·s, stride s)`` writes output row ``s·q + r`` from input rows
    ``q − m + 1 … q`` with kernel rows ``r + s·j``. The same sums are a ``Conv2d`` with an
    ``m × m`` kernel and ``m − 1`` padding producing ``out·s²`` channels, one per sub-pixel
    offset ``r``, rearranged by ``pixel_shuffle(s)``. ``output_padding`` rows are added at
    the bottom/right, holding the bias as in ``ConvTranspose2d``.

    Without ``output_padding`` the output is a permutation of the convolution's plus the
    bias: :meth:`sub_pixel_logits` gives it unpermuted (channel ``c·s² + r_y·s + r_x`` at
    ``(q_y, q_x)`` is output channel ``c`` at ``(s·q_y + r_y, s·q_x + r_x)``), and
    :meth:`to_sub_pixels` lays a tensor of the output's shape out the same way, so that a
    loss summed over pixels never needs the shuffle.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int,
        *,
        output_padding: tuple[int, int] = (0, 0),
    ) -> None:
        super().__init__()
        if kernel_size % stride != 0:
            raise ValueError("kernel_size must be a multiple of stride")
        self.multiple = kernel_size // stride
        self.stride = stride
        self.out_channels = out_channels
        self.output_padding = output_padding
        self.conv = nn.Conv2d(
            in_channels,
            out_channels * stride * stride,
            self.multiple,
            padding=self.multiple - 1,
            bias=False,
        )
        self.bias = nn.Parameter(torch.zeros(out_channels))
        # ConvTranspose2d's default initialisation, on the equivalent weight.
        fan = out_channels * kernel_size * kernel_size
        bound = 1.0 / math.sqrt(fan)
        nn.init.uniform_(self.conv.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    @property
    def is_permutation(self) -> bool:
        """Whether the output is the sub-pixel output permuted (no ``output_padding``)."""
        return tuple(self.output_padding) == (0, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.is_permutation:
            return self.shuffle(self.sub_pixel_logits(x))
        y = self.shuffle(self.conv(x))
        pad_h, pad_w = self.output_padding
        y = F.pad(y, (0, pad_w, 0, pad_h))
        return y + self.bias[None, :, None, None]

    def shuffle(self, y: torch.Tensor) -> torch.Tensor:
        """``pixel_shuffle(y, s)``, contiguous.

        For one output channel as a permuted view copied once (3.7 ms instead of 10.5 ms
        for 256 channels-last ``(16, 21, 21)`` blocks on one core); ``F.pixel_shuffle``
        otherwise, which is faster there.
        """
        if self.out_channels != 1:
            return F.pixel_shuffle(y, self.stride)
        batch, _, height, width = y.shape
        s = self.stride
        blocks = y.unflatten(1, (1, s, s)).permute(0, 1, 4, 2, 5, 3)
        return blocks.reshape(batch, 1, height * s, width * s)

    def sub_pixel_logits(self, x: torch.Tensor) -> torch.Tensor:
        """``forward(x)`` before the shuffle: ``(B, out·s², h, w)`` (no ``output_padding``).

        Each output channel's bias is the bias of its ``s²`` sub-pixel channels, added by
        the convolution itself rather than in a pass of its own.
        """
        bias = self.bias.repeat_interleave(self.stride * self.stride)
        return self.conv._conv_forward(x, self.conv.weight, bias)

    def to_sub_pixels(
        self, y: torch.Tensor, memory_format: torch.memory_format = torch.contiguous_format
    ) -> torch.Tensor:
        """A ``(B, out, H, W)`` tensor in :meth:`sub_pixel_logits`'s layout, ``memory_format``.

        ``pixel_unshuffle(y, s)``; channels-last in one strided copy.
        """
        if memory_format != torch.channels_last:
            return F.pixel_unshuffle(y, self.stride).contiguous(memory_format=memory_format)
        batch, channels, height, width = y.shape
        s = self.stride
        out = torch.empty(
            (batch, channels * s * s, height // s, width // s),
            dtype=y.dtype, device=y.device, memory_format=torch.channels_last,
        )
        # out's memory order is (b, q_y, q_x, c, r_y, r_x): y's with r_y and q_x swapped.
        # The r_x runs of s elements move together; as one word each when they fit one
        # (uint8 frames, s = 4: an int32), which makes the copy 15 times faster.
        word = _WORDS.get(y.element_size() * s)
        if (
            word is not None
            and width % s == 0
            and y.stride(-1) == 1
            and all(stride % s == 0 for stride in y.stride()[:-1])
        ):  # (a channel slice of a stack qualifies)
            src = y.view(word).unflatten(2, (height // s, s))
            dest = out.permute(0, 2, 3, 1).reshape(-1).view(word)
            dest.view(batch, height // s, width // s, channels, s).copy_(
                src.permute(0, 2, 4, 1, 3)
            )
            return out
        blocks = y.unflatten(2, (height // s, s)).unflatten(4, (width // s, s))
        out.permute(0, 2, 3, 1).unflatten(3, (channels, s, s)).copy_(
            blocks.permute(0, 2, 4, 1, 3, 5)
        )
        return out


def _squared_error_of_logits(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per sample ``Σ (σ(z) − t)²`` over all dimensions but the first."""
    return (torch.sigmoid(logits) - target).square().sum(dim=tuple(range(1, logits.dim())))


def _conv_dtype(device: torch.device) -> torch.dtype:
    """The dtype a convolution computes in here: the autocast dtype when autocast is on."""
    if torch.is_autocast_enabled(device.type):
        return torch.get_autocast_dtype(device.type)
    return torch.float32


def _reusable(
    workspace: dict[str, torch.Tensor],
    key: str,
    shape: tuple[int, ...] | torch.Size,
    dtype: torch.dtype,
    device: torch.device,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> torch.Tensor:
    """``workspace[key]`` if it is a tensor of this kind, else a new one, kept there.

    Tensors of tens of MB allocated anew are mapped in anew: 7,056 page faults for every
    29 MB (a chunk of 256 Atari stacks as float32), which took as long as converting the
    frames into them. Kept tensors are written over instead.
    """
    out = workspace.get(key)
    if (
        out is None
        or out.shape != tuple(shape)
        or out.dtype != dtype
        or out.device != device
        or not out.is_contiguous(memory_format=memory_format)
    ):
        out = torch.empty(shape, dtype=dtype, device=device, memory_format=memory_format)
        workspace[key] = out
    return out


def _frames_for_conv(
    frames: torch.Tensor,
    memory_format: torch.memory_format,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``convolution_input(frames, memory_format)``, written into ``out`` when it fits.

    ``out``: a kept tensor of the right shape, dtype and layout. One copy into it took
    69–76 ms for 1,024 uint8 Atari stacks (1 and 2 threads), against 130–150 ms for
    ``convolution_input``, whose fresh 115 MB output is page-faulted in on every call.
    (Copying one channel at a time, 16 stacks at a time, was faster on one idle core,
    45 ms, but its 256 small parallel regions took 0.5–2 s on two loaded ones.)
    """
    dtype = _conv_dtype(frames.device)
    if out is None or out.shape != frames.shape or out.dtype != dtype or (
        out.device != frames.device or not out.is_contiguous(memory_format=memory_format)
    ):
        return convolution_input(frames, memory_format)
    return out.copy_(frames)


def _stacks_differ(frames: torch.Tensor, next_frames: torch.Tensor) -> torch.Tensor:
    """Per sample: whether ``frames[:, 1:]`` and ``next_frames[:, :-1]`` differ, ``(B,)``.

    On contiguous uint8 ``(B, C, H, W)`` stacks compared 8 bytes at a time.
    """
    batch, channels, height, width = frames.shape
    plane = height * width
    if (
        frames.dtype == next_frames.dtype == torch.uint8
        and frames.is_contiguous()
        and next_frames.is_contiguous()
        and plane % 8 == 0
    ):
        words = plane // 8
        a = frames.reshape(batch, -1).view(torch.int64)[:, words:]
        b = next_frames.reshape(batch, -1).view(torch.int64)[:, : (channels - 1) * words]
        return (a != b).any(dim=1)
    return (frames[:, 1:] != next_frames[:, :-1]).flatten(1).any(1)


class FrameDynamicsModel(nn.Module):
    """One-hidden-layer convolutional transition model for stacked frames.

    Layouts: ``layout="CHW"`` (the default) takes and returns ``(B, C, H, W)`` stacks,
    ``layout="HWC"`` takes and returns ``(B, H, W, C)`` stacks (the channels-last stacks of
    SB3's ``VecFrameStack``); ``obs_shape`` is one observation's shape in that layout. The
    ``"HWC"`` model permutes its input to ``(C, H, W)`` (a view), computes exactly what the
    ``"CHW"`` model computes on the permuted stack, and permutes its prediction back; in
    both layouts the last of the ``C`` channels is the newest frame. (Its convolutions run on
    the permuted view; :meth:`use_channels_last` makes them take that view without a copy.)

    Architecture (``H = W = 84``, ``C = 4`` for Atari):

    * input: the frames scaled to ``[0, 1]`` with the one-hot action concatenated as ``A``
      constant planes, ``(C + A, H, W)``;
    * hidden layer: ``Conv2d(C + A, hidden_channels, 8, stride 4)`` + ReLU, ``(32, 20, 20)``;
    * frame head: a transposed convolution ``(hidden_channels → K, 8, stride 4)`` + sigmoid,
      back to ``(K, H, W)``, computed as a sub-pixel convolution (:class:`SubPixelUpsample`:
      the same function as ``ConvTranspose2d``, a test checks it, without oneDNN's slow CPU
      path for transposed convolutions);
    * reward head: ``Linear(hidden_channels·20·20, 1)`` on the hidden layer's features,
      detached: the reward loss trains the head alone, so that the transition loss
      ``c_T·L_T`` alone shapes the one hidden layer (see :func:`detached_features`);
      ``detach_reward=False`` lets its gradient through (the model of before the fidelity
      fix: :data:`wrappers.choices.MODEL_OBJECTIVES`);
    * a skip from the input: the frame head's output is added, before the sigmoid, to
      ``logit(f)`` of the frame ``f`` that the predicted one follows (``logit`` clamped at
      ``1e-3``), so the untrained model predicts "nothing moves" and learns the changes.

    Measured on 6,000 random-policy transitions (4 epochs of Adam at 2.5e-4 on 5,000, tested on
    1,000): without the skip the newest frame's squared error was 0.048–0.078 (Breakout,
    Seaquest), 100–300 times that of copying the last frame (0.00025, 0.00047); with it
    0.00031 and 0.00052. 32 hidden channels did as well as 64 at half the cost.

    ``predict="newest"`` (the default) sets ``K = 1``: the model predicts only the newest
    frame of ``s_{t+1}`` and copies the ``C − 1`` frames that ``s_t`` already holds through
    (frame stacking shifts them by one), so its error is all on what is unknown and the frame
    head is ``C`` times cheaper. ``predict="all"`` predicts all ``C`` frames, as a literal
    reading of the paper would. Both return the observations' layout.

    The hidden convolution has no padding, so a constant action plane contributes the same
    amount at every output position: the sum of its kernel. We add that sum as an
    action-dependent bias instead of materialising ``A`` planes of ``H × W`` floats; this is
    the same function as the concatenation (a test checks it) at a fraction of the memory.

    Besides ``forward``, two paths compute the same numbers with less memory traffic (tests
    check both against ``forward``): :meth:`training_inputs` + :meth:`training_errors_from`
    (what :class:`~wrappers.model_trainer.DynamicsModelTrainer` trains with: the frames
    converted once per rollout, the skip's ``logit`` and the target computed once per
    rollout, the loss summed in the frame head's sub-pixel layout, where no shuffle is
    needed), and :meth:`predict_with_errors` (what :func:`~wrappers.compute_pome` evaluates
    with: the predicted stack written once, in the layout the critic reads, and ``L_T`` of
    the copied frames taken from the frames themselves).
    """

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        num_actions: int,
        *,
        hidden_channels: int = 32,
        predict: str = "newest",
        kernel_size: int = 8,
        stride: int = 4,
        layout: str = "CHW",
        detach_reward: bool = True,
    ) -> None:
        super().__init__()
        if predict not in FRAME_PREDICTIONS:
            raise ValueError(f"predict must be 'newest' or 'all', got {predict!r}")
        if layout not in ("CHW", "HWC"):
            raise ValueError(f"layout must be 'CHW' or 'HWC', got {layout!r}")
        if layout == "CHW":
            channels, height, width = obs_shape
        else:
            height, width, channels = obs_shape
        if height < kernel_size or width < kernel_size:
            raise ValueError(
                f"frames of {height}x{width} are smaller than the {kernel_size}x{kernel_size} "
                "kernel of the default frame model; pass a dynamics_model"
            )
        self.obs_shape = tuple(obs_shape)
        self.layout = layout
        self.detach_reward = _check_bool("detach_reward", detach_reward)
        self.frame_shape = (channels, height, width)
        """One stack's shape as the convolutions see it, ``(C, H, W)``, whatever the layout."""
        self.num_actions = num_actions
        self.predict = predict
        self.input_channels = channels + num_actions
        self.hidden = nn.Conv2d(self.input_channels, hidden_channels, kernel_size, stride)
        hidden_h = (height - kernel_size) // stride + 1
        hidden_w = (width - kernel_size) // stride + 1
        out_pad = (
            height - ((hidden_h - 1) * stride + kernel_size),
            width - ((hidden_w - 1) * stride + kernel_size),
        )
        out_channels = 1 if predict == "newest" else channels
        self.frame_head = SubPixelUpsample(
            hidden_channels, out_channels, kernel_size, stride, output_padding=out_pad
        )
        self.reward_head = nn.Linear(hidden_channels * hidden_h * hidden_w, 1)
        self.memory_format = torch.contiguous_format
        self._scratch: dict[str, torch.Tensor] = {}
        """:meth:`predict_with_errors`'s converted input and predicted stack, kept between
        calls (not parameters, not in the state dict)."""

    def use_channels_last(self) -> FrameDynamicsModel:
        """Runs the convolutions in channels-last layout (the same function, laid out for speed)."""
        self.memory_format = torch.channels_last
        return self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def to_frames(self, obs: torch.Tensor) -> torch.Tensor:
        """A batch in the model's layout as ``(B, C, H, W)`` (for ``"HWC"``, a permuted view)."""
        return obs if self.layout == "CHW" else obs.permute(0, 3, 1, 2)

    def from_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` frames in the model's layout, contiguous for ``"HWC"``."""
        return frames if self.layout == "CHW" else frames.permute(0, 2, 3, 1).contiguous()

    def hidden_features(self, frames: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """ReLU(conv([frames/255, one_hot(a) planes])), computed without the planes.

        ``frames`` are ``(B, C, H, W)`` in either layout (see :meth:`to_frames`). The 1/255
        scaling is folded into the kernel (``conv(x/255, W) = conv(x, W/255)``), which saves a
        pass over the frames.
        """
        return self._hidden(_frames_for_conv(frames, self.memory_format), actions)

    def _hidden(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """:meth:`hidden_features` of frames already converted for the convolution."""
        channels = self.frame_shape[0]
        weight = self.hidden.weight
        h = F.conv2d(x, weight[:, :channels] / 255.0, self.hidden.bias, self.hidden.stride)
        action_bias = weight[:, channels:].sum(dim=(2, 3))  # (hidden, A)
        # In the convolution's dtype, so that the layers after it need no cast of ``h``. In
        # place: the convolution's backward needs its input and weight, not its output.
        h = h.add_(action_bias.t()[actions.long()][:, :, None, None].to(h.dtype))
        return F.relu(h, inplace=True)

    def _reward(self, h: torch.Tensor) -> torch.Tensor:
        """``r̂`` from the hidden features (detached unless ``detach_reward`` is off), ``(B,)``.

        A channels-last ``h`` is read in its own memory order with the head's weight
        permuted to match (the same dot product), instead of copied to ``(C, H, W)`` order.
        """
        features = h.detach() if self.detach_reward else h
        if features.is_contiguous() or not features.is_contiguous(
            memory_format=torch.channels_last
        ):
            return self.reward_head(features.flatten(1)).squeeze(-1)
        batch, channels, height, width = features.shape
        weight = self.reward_head.weight.reshape(1, channels, height, width)
        weight = weight.permute(0, 2, 3, 1).reshape(1, -1)
        flat = features.permute(0, 2, 3, 1).reshape(batch, -1)  # a view
        return F.linear(flat, weight, self.reward_head.bias).squeeze(-1)

    def _follows(self, frames: torch.Tensor) -> torch.Tensor:
        """The frames the predicted ones follow: the newest, or ``s_t`` shifted by one."""
        if self.predict == "newest":
            return frames[:, -1:]
        return torch.cat([frames[:, 1:], frames[:, -1:]], 1)

    def _input_and_stack(
        self, frames: torch.Tensor, layout: torch.memory_format
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Buffers for :meth:`predict_with_errors`: the converted input and the predicted stack.

        The stack ``s_{t+1} = [f_1 … f_{C−1}, f̂_C]`` holds ``C − 1`` of the input's frames
        ``[f_0 … f_{C−1}]``, one channel further on: in one buffer, the stack is the input
        viewed one channel stride later (one float in channels-last memory, one plane in
        ``(C, H, W)``), so its known frames are in place once the input is converted and
        only the new frame is written, over the input's ``f_0`` of the next pixel or
        sample, after the hidden convolution has read it. Shared when the input is float32
        (no autocast) in the stack's layout; otherwise two buffers. Both are the model's
        (:attr:`_scratch`), reused by the next call.
        """
        scratch = self._scratch
        shape, device = frames.shape, frames.device
        dtype = _conv_dtype(device)
        if dtype != torch.float32 or layout != self.memory_format:
            x = _reusable(scratch, "input", shape, dtype, device, self.memory_format)
            stack = _reusable(scratch, "stack", shape, torch.float32, device, layout)
            return x, stack
        batch, channels, height, width = shape
        if layout == torch.channels_last:
            strides = (channels * height * width, 1, width * channels, channels)
        else:
            strides = (channels * height * width, height * width, width, 1)
        shift = strides[1] if self.predict == "newest" else 0
        flat = _reusable(scratch, "shared", (batch * strides[0] + shift,), dtype, device)
        return flat.as_strided(shape, strides, 0), flat.as_strided(shape, strides, shift)

    def _predicted_frames(self, obs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """The frames the model predicts (``K`` of them), in ``[0, 1]``; ``(B, C, H, W)``."""
        logits = self.frame_head(h) + torch.logit(self._follows(obs) / 255.0, eps=1e-3)
        return torch.sigmoid(logits)

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(T̂(s, a), r̂(s, a))``: the next stack in ``obs``'s units and layout, ``(B,)``."""
        obs = self.to_frames(obs)
        h = self.hidden_features(obs, actions)
        frames = self._predicted_frames(obs, h) * 255.0
        if self.predict == "newest":
            frames = torch.cat([obs[:, 1:], frames], dim=1)
        reward = self._reward(h)
        return self.from_frames(frames), reward

    # -------------------------------------------------------------------- training
    def training_errors(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample ``L_T`` and ``r̂`` for training, without building the whole prediction.

        ``L_T = ‖s_{t+1}/255 − T̂(s_t, a_t)/255‖²``, summed over all ``C`` frames. With
        ``predict="newest"`` the copied frames' share has no gradient (and is zero wherever
        the observations are frame stacks), so it is left out: the squared error summed over
        the new frame's pixels. This skips building, scaling and comparing the copied frames.
        (The same as :meth:`training_errors_from` of :meth:`training_inputs`.)
        """
        return self.training_errors_from(*self.training_inputs(obs, actions, next_obs))

    def training_inputs(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        next_obs: torch.Tensor,
        *,
        workspace: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """What :meth:`training_errors_from` takes, per sample, for a whole rollout at once.

        ``(frames, actions, skip, target)``: the frames converted to the convolution's dtype
        and layout (one pass over the rollout instead of one per minibatch and epoch), the
        actions, ``logit`` of the frames the predicted ones follow and the target frames in
        ``[0, 1]`` (the frame head's sub-pixel layout when it has no ``output_padding``).
        Nothing here depends on the parameters. Call it without gradient, under the autocast
        the training runs under. ``workspace``: a dict the caller keeps between rollouts;
        the converted frames are written into a tensor kept there (valid until the next
        call with that dict) instead of a new one, which saves the page faults of a fresh
        rollout-sized allocation.
        """
        frames, next_frames = self.to_frames(obs), self.to_frames(next_obs)
        ws: dict[str, torch.Tensor] = {} if workspace is None else workspace
        x = _reusable(ws, "frames", frames.shape, _conv_dtype(frames.device), frames.device,
                      self.memory_format)
        x = _frames_for_conv(frames, self.memory_format, x)
        follows = self._follows(frames)
        newest = next_frames[:, -1:] if self.predict == "newest" else next_frames
        head = self.frame_head
        if head.is_permutation:
            # Permuted first (the frames as stored, 4 times fewer bytes), then scaled: the
            # same numbers as permuting logit(f / 255) and f / 255.
            follows = head.to_sub_pixels(follows, self.memory_format)
            newest = head.to_sub_pixels(newest, self.memory_format)
            kind = (torch.float32, frames.device, self.memory_format)
            skip = torch.div(follows, 255.0, out=_reusable(ws, "skip", follows.shape, *kind))
            skip = torch.logit(skip, eps=1e-3, out=skip)
            target = torch.div(newest, 255.0, out=_reusable(ws, "target", newest.shape, *kind))
        else:
            skip = torch.logit(follows.float() / 255.0, eps=1e-3)
            target = newest.float() / 255.0
        return x, actions, skip, target

    def training_errors_from(
        self, frames: torch.Tensor, actions: torch.Tensor, skip: torch.Tensor,
        target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample ``L_T`` and ``r̂`` of rows of :meth:`training_inputs` (see
        :meth:`training_errors`): the squared error summed over the predicted frames'
        pixels, in ``[0, 1]`` units."""
        h = self._hidden(frames, actions)
        if self.frame_head.is_permutation:
            # Σ over pixels is the same sum in the sub-pixel order: no shuffle, forward or back.
            logits = self.frame_head.sub_pixel_logits(h).add_(skip)
            errors = _squared_error_of_logits(logits, target)
        else:
            predicted = torch.sigmoid(self.frame_head(h) + skip)
            errors = (predicted.float() - target).pow(2).flatten(1).sum(1)
        return errors, self._reward(h)

    # ------------------------------------------------------------------ evaluation
    def predict_with_errors(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        true_next: torch.Tensor,
        obs_scale: float = 255.0,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(T̂(s, a), r̂(s, a), L_T)`` for :func:`~wrappers.compute_pome`, without gradient.

        The same numbers as ``forward`` followed by
        :func:`~wrappers.pome_core.transition_errors` against ``true_next`` (a test checks
        it), computed with fewer passes: ``obs`` may stay uint8 (it is converted once, for
        the hidden convolution); the predicted stack is float32, written once, in the
        layout the critic's convolution reads (channels-last after :meth:`use_channels_last`;
        for ``"HWC"`` a contiguous ``(B, H, W, C)``); the copied frames' share of ``L_T`` is
        ``‖s_t[1:] − s_{t+1}[:−1]‖²``, zero without a float pass where they are equal (frame
        stacks), computed only for the samples where they differ. The stack returned is a
        buffer of the model's, written over by the next call: use it before then.
        """
        frames, nxt = self.to_frames(obs), self.to_frames(true_next)
        channels = frames.shape[1]
        layout = torch.channels_last if self.layout == "HWC" else self.memory_format
        x, stack = self._input_and_stack(frames, layout)
        h = self._hidden(_frames_for_conv(frames, self.memory_format, x), actions)
        # The predicted frames as forward computes them, in [0, 255]. For "newest" the
        # stack's first C − 1 frames are already in place (see _input_and_stack); the new
        # frame is written over what was the converted input, which the hidden
        # convolution is done with.
        first = 0 if self.predict == "all" else channels - 1
        new = stack[:, first:]
        torch.mul(self._predicted_frames(frames, h).float(), 255.0, out=new)
        if stack.data_ptr() != x.data_ptr() + x.element_size() * x.stride(1) and first:
            stack[:, :first].copy_(frames[:, 1:])  # not shared: copy the known frames over
        errors = (new - nxt[:, first:]).square().sum(dim=(1, 2, 3))
        if self.predict == "newest":
            differs = _stacks_differ(frames, nxt)
            if bool(differs.any()):
                rows = differs.nonzero().squeeze(1)
                known, next_known = frames[rows, 1:].float(), nxt[rows, :-1].float()
                copied = (known - next_known).square().flatten(1).sum(1)
                errors = errors.index_add(0, rows, copied)
        errors = errors / (obs_scale * obs_scale)
        reward = self._reward(h).float()
        pred = stack if self.layout == "CHW" else stack.permute(0, 2, 3, 1)
        return pred, reward, errors


class GridDynamicsModel(nn.Module):
    """One-hidden-layer convolutional transition model for small ``(H, W, C)`` binary grids.

    Layout: channels last only, ``obs_shape = (H, W, C)``; takes and returns ``(B, H, W, C)``.

    MinAtar's observations are ``10×10×C`` boolean grids, channels last. The model permutes
    them to ``(C, H, W)``, concatenates the one-hot action as ``A`` constant planes, applies
    ``Conv2d(C + A, hidden_channels, 3, padding 1)`` + ReLU (the hidden layer, 16 channels,
    as many as the agent's own convolution), and predicts every cell of ``s_{t+1}`` with
    ``Conv2d(hidden_channels, C, 3, padding 1)`` plus a skip from the input, ``k_c·(s − ½)``
    with a learned ``k_c`` per channel (initially 6), then a sigmoid; the reward head is
    ``Linear(hidden_channels·H·W, 1)`` on the detached hidden features (the reward loss
    trains the head alone, as in :class:`FrameDynamicsModel`; ``detach_reward=False`` lets
    its gradient through). Unlike frame stacks, no part of
    the next grid is known, so all of it is predicted. Output layout: ``(B, H, W, C)`` in
    ``[0, 1]``.

    Measured on 24,000 random-policy transitions (4 epochs on 20,000, tested on 4,000):
    held-out squared error 0.0070 (Breakout) and 0.0074 (SpaceInvaders) against 0.0128 and
    0.0096 for copying the grid; without the skip 0.0093 and 0.0136 (64 channels: 0.0086 and
    0.0103 at four times the cost).
    """

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        num_actions: int,
        *,
        hidden_channels: int = 16,
        detach_reward: bool = True,
    ) -> None:
        super().__init__()
        height, width, channels = obs_shape
        self.obs_shape = tuple(obs_shape)
        self.detach_reward = _check_bool("detach_reward", detach_reward)
        self.num_actions = num_actions
        self.hidden = nn.Conv2d(channels + num_actions, hidden_channels, 3, padding=1)
        self.grid_head = nn.Conv2d(hidden_channels, channels, 3, padding=1)
        self.skip_scale = nn.Parameter(torch.full((channels,), 6.0))
        self.reward_head = nn.Linear(hidden_channels * height * width, 1)

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.permute(0, 3, 1, 2)
        batch, _, height, width = x.shape
        planes = F.one_hot(actions.long(), self.num_actions).to(x.dtype)
        planes = planes[:, :, None, None].expand(batch, self.num_actions, height, width)
        h = F.relu(self.hidden(torch.cat([x, planes], dim=1)))
        logits = self.grid_head(h) + self.skip_scale[None, :, None, None] * (x - 0.5)
        grid = torch.sigmoid(logits).permute(0, 2, 3, 1)
        features = detached_features(h) if self.detach_reward else h.flatten(1)
        reward = self.reward_head(features).squeeze(-1)
        return grid, reward


class VectorDynamicsModel(nn.Module):
    """A small MLP transition model for flat vector observations ``(D,)`` (batches ``(B, D)``).

    Input: ``[s_t, one_hot(a_t)]`` (or the raw action vector for ``Box`` actions); two hidden
    layers of ``hidden_size`` with tanh; heads for the change ``s_{t+1} − s_t`` (the model
    predicts the change, which is small and centred, and adds ``s_t`` back) and for ``r̂``,
    the latter on the detached hidden features (the reward loss trains the head alone;
    ``detach_reward=False`` lets its gradient through).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        discrete_actions: bool,
        hidden_size: int = 64,
        detach_reward: bool = True,
    ) -> None:
        super().__init__()
        self.detach_reward = _check_bool("detach_reward", detach_reward)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.discrete_actions = discrete_actions
        self.body = nn.Sequential(
            nn.Linear(obs_dim + action_dim, hidden_size),
            nn.Tanh(),
            nn.Linear(hidden_size, hidden_size),
            nn.Tanh(),
        )
        self.delta_head = nn.Linear(hidden_size, obs_dim)
        self.reward_head = nn.Linear(hidden_size, 1)

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete_actions:
            a = F.one_hot(actions.long(), self.action_dim).to(obs.dtype)
        else:
            a = actions.to(obs.dtype).reshape(obs.shape[0], -1)
        h = self.body(torch.cat([obs, a], dim=-1))
        features = detached_features(h) if self.detach_reward else h
        return obs + self.delta_head(h), self.reward_head(features).squeeze(-1)


def _is_channels_first_image(space: spaces.Box) -> bool:
    """uint8 ``(C, H, W)`` frames: at most 16 channels first, then at least 8×8 pixels."""
    shape = space.shape
    return (
        space.dtype == np.uint8
        and len(shape) == 3
        and shape[0] <= 16
        and shape[1] >= 8
        and shape[2] >= 8
    )


def _is_channels_last_image(space: spaces.Box) -> bool:
    """uint8 ``(H, W, C)`` frames: at least 32×32 pixels (a MinAtar grid is 10×10), then at
    most 16 channels."""
    shape = space.shape
    return (
        space.dtype == np.uint8
        and len(shape) == 3
        and shape[0] >= 32
        and shape[1] >= 32
        and shape[2] <= 16
    )


def _is_small_grid(space: spaces.Box) -> bool:
    shape = space.shape
    binary = space.dtype == np.bool_ or (
        np.all(space.low == 0) and np.all(space.high == 1)
    )
    return len(shape) == 3 and binary and shape[0] <= 32 and shape[1] <= 32


def build_dynamics_model(
    observation_space: spaces.Space,
    action_space: spaces.Space,
    *,
    frame_prediction: str = "newest",
    detach_reward: bool = True,
) -> nn.Module:
    """The default ``(r̂, T̂)`` model for one env's observation and action spaces.

    ``detach_reward`` (every model): the reward head reads the transition's hidden features
    without gradient (the paper's objective), or, ``False``, with it (the model of before the
    fidelity fix).

    * ``(H, W, C)`` binary grids (bool, or ``low = 0, high = 1``) of at most 32×32 with a
      ``Discrete`` action (MinAtar's ``(10, 10, C)``): :class:`GridDynamicsModel`;
    * other ``(C, H, W)`` uint8 frames, ``C <= 16`` and ``H, W >= 8`` (ale-py's
      ``(4, 84, 84)``), with a ``Discrete`` action: :class:`FrameDynamicsModel`
      (``layout="CHW"``);
    * other ``(H, W, C)`` uint8 frames, ``H, W >= 32`` and ``C <= 16`` (SB3's
      ``VecFrameStack`` of ``(84, 84, 1)`` frames: ``(84, 84, 4)``), with a ``Discrete``
      action: :class:`FrameDynamicsModel` (``layout="HWC"``);
    * 1-d ``Box`` observations with ``Discrete`` or 1-d ``Box`` actions:
      :class:`VectorDynamicsModel`.

    Raises:
        ValueError: the spaces are none of these; pass ``dynamics_model=`` instead.
    """
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"the default dynamics model needs a Box observation space, got "
            f"{observation_space}; pass a dynamics_model"
        )
    discrete = isinstance(action_space, spaces.Discrete)
    if len(observation_space.shape) == 1:
        if discrete:
            return VectorDynamicsModel(
                observation_space.shape[0], int(action_space.n), discrete_actions=True,
                detach_reward=detach_reward,
            )
        if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
            return VectorDynamicsModel(
                observation_space.shape[0], action_space.shape[0], discrete_actions=False,
                detach_reward=detach_reward,
            )
        raise ValueError(
            f"the default dynamics model cannot handle the action space {action_space}; "
            "pass a dynamics_model"
        )
    if not discrete:
        raise ValueError(
            f"the default image and grid dynamics models need a Discrete action space, got "
            f"{action_space}; pass a dynamics_model"
        )
    # Binary grids first: MinAtar's (10, 10, C) grids, as bool or as 0/1 uint8 with C = 10
    # (Seaquest), would otherwise pass for 10 channels-first frames of 10 × C pixels.
    if _is_small_grid(observation_space):
        return GridDynamicsModel(
            observation_space.shape, int(action_space.n), detach_reward=detach_reward
        )
    if _is_channels_first_image(observation_space):
        return FrameDynamicsModel(
            observation_space.shape, int(action_space.n), predict=frame_prediction,
            detach_reward=detach_reward,
        )
    if _is_channels_last_image(observation_space):
        return FrameDynamicsModel(
            observation_space.shape, int(action_space.n), predict=frame_prediction, layout="HWC",
            detach_reward=detach_reward,
        )
    raise ValueError(
        f"the default dynamics model cannot handle observations of shape "
        f"{observation_space.shape} and dtype {observation_space.dtype}; pass a dynamics_model"
    )
