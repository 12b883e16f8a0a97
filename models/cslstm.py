"""CS-LSTM (Deo & Trivedi 2018, "Convolutional social pooling for vehicle trajectory prediction"), in metres.

The same inputs and output as MEATP (`models/meatp.py`): target_hist [B, 16, 2], nbr_hist [B, N, 16, 2],
nbr_mask [B, N] in the target's frame at t0 (metres); pred [B, T, 5] = (mu_x, mu_y, sigma_x, sigma_y, rho).

As in the paper (the unimodal variant, no manoeuvre classes):
  * one LSTM encoder shared by the target and every neighbour: Linear(2 -> 32) + LeakyReLU(0.1),
    then LSTM(32 -> 64); a vehicle's encoding is the last hidden state;
  * a social tensor: a 13 x 3 grid around the target (13 longitudinal cells of
    `grid_length_m / 13` ~ 4.6 m over y in [-30, 30) m, 3 lanes: the target's and the adjacent
    ones); each neighbour's encoding goes into the cell of its position at t0 — lane from its
    lateral offset x / lane_width_m (rounded), cell from its longitudinal offset y;
  * convolutional social pooling: conv 3x3 (64 -> 64) + LeakyReLU, conv 3x1 (64 -> 16) + LeakyReLU,
    max-pool (2, 1) with padding (1, 0) -> 16 x 5 = 80 features;
  * the target's own encoding through Linear(64 -> 32) + LeakyReLU (the "dynamics" embedding),
    concatenated with the pooled social features (112), repeated as the input of an LSTM decoder
    (128) at each of the T output steps, then Linear(128 -> 5) and the output head.
Choices made here: positions are divided by `pos_scale_m` before the input embedding; two
neighbours in one cell are summed (with 4.6 m cells this is rare); the mean of point k is k
constant-velocity steps plus the network's offset (`cv_prior`), and the encoder reads positions
relative to the target's constant-velocity motion (`comoving_inputs`), both as MEATP, so the
comparison of the two networks stays fair; the output head and the loss are
MEATP's (`gaussian_head`, sigma = sigma_min + softplus,
rho = rho_max tanh; the textbook bivariate NLL `bivariate_nll`: the reference implementation's loss
treats its exp() outputs as inverse sigmas, which we do not copy).
The grid is built with a one-hot matrix product (not scatter), so it exports to ONNX as a MatMul.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.meatp import cv_step_m, gaussian_head, sanitize_neighbours, static_dims
from services.windows import FUTURE_POINTS, HIST_POINTS, N_MAX


@dataclass(frozen=True)
class CSLSTMConfig:
    # lane width of the training roads (the run's meta.json): no default, a guessed width would put
    # neighbours in the wrong grid lanes without a word (SUMO's default 3.2 m, our scenarios 3.5 m)
    lane_width_m: float
    hist_len: int = HIST_POINTS
    fut_len: int = FUTURE_POINTS
    n_nbr: int = N_MAX
    input_embedding: int = 32
    encoder_size: int = 64
    dyn_embedding: int = 32
    decoder_size: int = 128
    conv1_channels: int = 64
    conv2_channels: int = 16
    grid_cells: int = 13          # longitudinal cells
    grid_lanes: int = 3           # target lane and its two neighbours
    grid_length_m: float = 60.0   # y in [-grid_length_m / 2, grid_length_m / 2)
    leaky_slope: float = 0.1
    pos_scale_m: float = 10.0
    mean_offset_scale_m: float = 1.0  # the head's mean output unit (an offset from point k's prior)
    sigma_min_m: float = 0.01
    rho_max: float = 0.99
    cv_prior: bool = True         # mean = constant-velocity extrapolation + learnt offset (as MEATP)
    cv_points: int = 5
    comoving_inputs: bool = True  # encoder inputs relative to the target's constant-velocity motion

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def social_features(self) -> int:
        # conv 3x3 and conv 3x1 (no padding) shrink the cells by 4, the lanes by 2; pool (2,1) pad (1,0)
        cells = (self.grid_cells - 4 + 2 * 1 - 2) // 2 + 1
        lanes = self.grid_lanes - 2
        return self.conv2_channels * cells * lanes


def social_grid_onehot(nbr_hist: torch.Tensor, nbr_mask: torch.Tensor, cfg: CSLSTMConfig) -> torch.Tensor:
    """[B, N, cells * lanes]: 1 where neighbour n sits at t0 (row-major: cell, lane); 0 if outside/absent."""
    x_m, y_m = nbr_hist[:, :, -1, 0], nbr_hist[:, :, -1, 1]
    cell_m = cfg.grid_length_m / cfg.grid_cells
    cell = torch.floor((y_m + cfg.grid_length_m / 2) / cell_m)
    lane = torch.round(x_m / cfg.lane_width_m) + (cfg.grid_lanes // 2)
    inside = (cell >= 0) & (cell < cfg.grid_cells) & (lane >= 0) & (lane < cfg.grid_lanes) & (nbr_mask > 0.5)
    index = torch.where(inside, cell * cfg.grid_lanes + lane, torch.full_like(cell, -1.0))
    positions = torch.arange(cfg.grid_cells * cfg.grid_lanes, dtype=index.dtype, device=index.device)
    return (index[..., None] == positions).to(nbr_hist.dtype)


class CSLSTM(nn.Module):
    def __init__(self, cfg: CSLSTMConfig):
        super().__init__()
        self.cfg = cfg
        self.ip_emb = nn.Linear(2, cfg.input_embedding)
        self.enc_lstm = nn.LSTM(cfg.input_embedding, cfg.encoder_size, batch_first=True)
        self.dyn_emb = nn.Linear(cfg.encoder_size, cfg.dyn_embedding)
        self.soc_conv = nn.Conv2d(cfg.encoder_size, cfg.conv1_channels, 3)
        self.conv_3x1 = nn.Conv2d(cfg.conv1_channels, cfg.conv2_channels, (3, 1))
        self.soc_maxpool = nn.MaxPool2d((2, 1), padding=(1, 0))
        self.dec_lstm = nn.LSTM(cfg.social_features + cfg.dyn_embedding, cfg.decoder_size, batch_first=True)
        self.op = nn.Linear(cfg.decoder_size, 5)
        nn.init.zeros_(self.op.weight)  # start as constant velocity (with cv_prior), as MEATP
        nn.init.zeros_(self.op.bias)

    def _leaky(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x, self.cfg.leaky_slope)

    def _encode_tracks(self, xy_m: torch.Tensor) -> torch.Tensor:
        """[M, L, 2] -> last hidden state [M, encoder_size]."""
        _, (h, _) = self.enc_lstm(self._leaky(self.ip_emb(xy_m / self.cfg.pos_scale_m)))
        return h[-1]

    def encode(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
               packed: bool = True) -> torch.Tensor:
        """The decoder's input: [B, dyn_embedding + social_features].

        `packed` encodes the present neighbours only (the same numbers, faster in torch); the
        exported graphs use the dense form."""
        c = self.cfg
        nbr_hist = sanitize_neighbours(nbr_hist, nbr_mask)
        onehot = social_grid_onehot(nbr_hist, nbr_mask, c)                           # [B, N, G]
        if c.comoving_inputs:  # as MEATP: positions in the frame moving with the target (t0 unchanged)
            k = torch.arange(1 - int(target_hist.shape[1]), 1, dtype=target_hist.dtype,
                             device=target_hist.device)
            motion = cv_step_m(target_hist, c.cv_points) * k[None, :, None]
            target_hist, nbr_hist = target_hist - motion, nbr_hist - motion[:, None]
        if packed:
            present = torch.nonzero(nbr_mask > 0.5, as_tuple=True)
            n_target = target_hist.shape[0]
            enc_all = self._encode_tracks(torch.cat([target_hist, nbr_hist[present]], dim=0))
            enc_target = enc_all[:n_target]
            enc_nbr = enc_all.new_zeros(n_target, nbr_hist.shape[1], c.encoder_size)
            enc_nbr = enc_nbr.index_put(present, enc_all[n_target:])                 # [B, N, E]
        else:
            # one shared encoder over the target and all neighbour tracks at once
            tracks = torch.cat([target_hist.unsqueeze(1), nbr_hist], dim=1)         # [B, N+1, L, 2]
            n_tracks, hist_len, _ = static_dims(tracks)
            enc = self._encode_tracks(tracks.reshape(-1, hist_len, 2))
            enc = enc.reshape(-1, n_tracks, c.encoder_size)                          # [B, N+1, E]
            enc_target, enc_nbr = enc[:, 0], enc[:, 1:]
        hist_enc = self._leaky(self.dyn_emb(enc_target))
        grid = onehot.transpose(1, 2) @ enc_nbr                                      # [B, G, E]
        grid = grid.reshape(-1, c.grid_cells, c.grid_lanes, c.encoder_size).permute(0, 3, 1, 2)
        soc = self.soc_maxpool(self._leaky(self.conv_3x1(self._leaky(self.soc_conv(grid)))))
        return torch.cat([soc.reshape(-1, c.social_features), hist_enc], dim=1)

    def decode_from(self, enc: torch.Tensor, base_m: torch.Tensor) -> torch.Tensor:
        """enc [B, F], base_m [B, T, 2] the mean before the learnt offset -> pred [B, T, 5]."""
        c = self.cfg
        h_dec, _ = self.dec_lstm(enc.unsqueeze(1).repeat(1, int(base_m.shape[1]), 1))
        return gaussian_head(self.op(h_dec), base_m, c.mean_offset_scale_m, c.sigma_min_m, c.rho_max)

    def mean_base(self, target_hist: torch.Tensor, horizon_points: int) -> torch.Tensor:
        """[B, T, 2]: k constant-velocity steps at future point k (zeros without `cv_prior`)."""
        k = torch.arange(1, horizon_points + 1, dtype=target_hist.dtype, device=target_hist.device)
        step = cv_step_m(target_hist, self.cfg.cv_points)
        return step * k[None, :, None] if self.cfg.cv_prior else torch.zeros_like(step * k[None, :, None])

    def forward(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
                fut: torch.Tensor | None = None, packed: bool = True) -> torch.Tensor:
        """pred [B, T, 5]; `fut` is accepted (and unused) so training treats both models alike."""
        return self.decode(target_hist, nbr_hist, nbr_mask, packed=packed)

    def decode(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
               horizon_points: int | None = None, packed: bool = True) -> torch.Tensor:
        """pred [B, horizon_points, 5]; the decoder's first h points do not depend on later ones."""
        horizon = self.cfg.fut_len if horizon_points is None else horizon_points
        if not 1 <= horizon <= self.cfg.fut_len:
            raise ValueError(f"horizon_points must be in 1..{self.cfg.fut_len}, got {horizon}")
        enc = self.encode(target_hist, nbr_hist, nbr_mask, packed)
        return self.decode_from(enc, self.mean_base(target_hist, horizon))
