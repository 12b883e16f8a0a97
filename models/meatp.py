"""MEATP: the multi-encoder attention based trajectory predictor (paper Section 4.1), in one file.

Inputs (the contract of `services/windows.py`, target frame at t0, metres):
  target_hist [B, 16, 2], nbr_hist [B, N, 16, 2], nbr_mask [B, N] (1 = slot holds a neighbour).
Output: pred [B, T, 5] = (mu_x, mu_y, sigma_x, sigma_y, rho) per future point, metres.

Architecture, as the paper describes it (Section 4.1.2, experiment details of Section 5.1):
  * N+1 encoders. Encoder 0 reads the target's history; encoders 1..N read the neighbour slots.
    Each: input embedding Linear(2 -> d_model) of the (scaled) positions plus a sinusoidal
    positional encoding, then `n_enc_layers` x [multi-head self-attention, position-wise FF
    d_model -> d_ff -> d_model with ReLU], residual + LayerNorm around each sub-layer (post-LN as in
    Vaswani et al.). d_model 16, 8 heads, FF 16 -> 32 -> 16.
  * One autoregressive decoder over the T future points: masked self-attention, then the
    multi-encoder attention, then FF, residual + LayerNorm around each.
  * Multi-encoder attention: M_i = Multihead(Q_0, K_i, V_i) for every encoder i, with masked-out
    neighbour slots' M_i set to 0, then concat(M_0, ..., M_N) W^M back to d_model.

Choices the paper leaves open (documented here, the one place they are made):
  * Weight sharing. Encoder 0 (target) has its own weights. The N neighbour encoders share one set
    of weights by default (`share_nbr_encoders=True`): slot identity is still kept, because W^M sees
    each slot's M_i at its own position of the concatenation, and sharing gives the neighbour
    encoders N times the training signal. `share_nbr_encoders=False` gives every slot its own
    encoder. The decoder's cross-attention (W^Q, W^K, W^V, W^O of each M_i) follows the same rule:
    one for the target, one shared by (or one per) neighbour slot.
  * Normalisation. Positions are divided by `pos_scale_m` (10 m) before the embeddings.
  * Mean parameterisation. The head predicts the step from the decoder's input point, as a
    correction of the target's constant-velocity step (`cv_prior`, the least-squares slope of its
    last `cv_points` history points, as `models.cv`):
    mu_k = z_{k-1} + v_cv + mean_offset_scale_m * delta_k, with z_0 = (0, 0) the target at t0 (the
    start token), z_{k-1} the true point k-1 under teacher forcing and the predicted mean mu_{k-1} when
    decoding. The network thus starts from physics and learns how traffic departs from it, which a
    16-wide network trained for minutes on a CPU cannot otherwise learn to centimetre precision
    (the detector compares 0.2 s predictions with observations). `cv_prior=False` drops v_cv.
    The head starts at zero (an untrained model is constant velocity) and its mean unit is 0.1 m
    per step, the size of a normal departure from constant velocity in 0.2 s: Adam's steps (about
    the learning rate in the raw unit) then move the mean by millimetres, not decimetres.
  * sigma = sigma_min_m + softplus(raw) metres (> 0, never overflows, floors the NLL), and
    rho = rho_max * tanh(raw) so |rho| <= rho_max < 1 even where tanh rounds to 1 in float32.
  * Input frame. With `comoving_inputs` every position fed to an embedding (the target's and the
    neighbours' histories, the decoder's previous points) is taken relative to the target's
    constant-velocity motion: p(k) - k v_cv at model step k (k <= 0 in the history). A Galilean
    change of frame: the network still reads positions, but in a frame moving with the target,
    where a neighbour's gap and relative speed, and the target's own acceleration, are what is
    left to see (in the road frame they hide under 5 m per step of plain motion).
  * One encoder layer and one decoder layer (the paper draws one of each); no dropout.
  * The decoder's self-attention sees the tokens up to its own (causal mask); a KV cache when decoding.
  * Loss: `trajectory_loss` = nll_weight * mean bivariate-Gaussian NLL + l2_weight * mean Euclidean
    error, with the larger weight on L2 as the paper asks (defaults 0.1 and 1.0). The paper sums over
    the T points; we average over points and batch, which only rescales the loss.

Speed: the encoders and every encoder's K_i, V_i projections are computed once per forward; each
decoding step then costs one query against them, see `decode`. The exported graphs run the
neighbour encoders on the present neighbours only (`encode(packed=True)`); the attention lays its
eight 2-dimensional heads along their own axis for many queries and along the query axis for one
(`MultiHeadAttention`); linear layers are single 2-D products (`Dense`). Precision of the graphs:
`models.export` (the 25-point graph computes in float64).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from services.windows import FUTURE_POINTS, HIST_POINTS, N_MAX

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class MEATPConfig:
    hist_len: int = HIST_POINTS  # history points (5 Hz, including t0)
    fut_len: int = FUTURE_POINTS  # future points predicted (5 Hz)
    n_nbr: int = N_MAX          # neighbour slots (N_max)
    d_model: int = 16
    n_heads: int = 8
    d_ff: int = 32
    n_enc_layers: int = 1
    n_dec_layers: int = 1
    share_nbr_encoders: bool = True
    pos_scale_m: float = 10.0   # positions are divided by this before the embeddings
    mean_offset_scale_m: float = 0.1  # the head's mean output unit (metres per model step)
    sigma_min_m: float = 0.01   # floor of the predicted standard deviations
    rho_max: float = 0.99       # |rho| <= rho_max
    cv_prior: bool = True       # the mean's step = constant-velocity step + learnt correction
    cv_points: int = 5          # history points of the constant-velocity fit (0.8 s)
    comoving_inputs: bool = True  # embed positions relative to the target's constant-velocity motion

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------- shared pieces
# (CS-LSTM uses the same output head and loss: see models/cslstm.py)


def gaussian_head(raw: torch.Tensor, mu_base_m: torch.Tensor, mean_offset_scale_m: float,
                  sigma_min_m: float, rho_max: float) -> torch.Tensor:
    """raw [..., 5] -> (mu_x, mu_y, sigma_x, sigma_y, rho), mu = mu_base + mean_offset_scale * raw[:2]."""
    mu = mu_base_m + mean_offset_scale_m * raw[..., 0:2]
    # softplus in float32 whatever the model's dtype: onnxruntime has no float64 Softplus, and the
    # sigmas are not fed back into the decoding, so a float64 graph (`models.export`) loses nothing
    sigma = sigma_min_m + F.softplus(raw[..., 2:4].float()).to(raw.dtype)
    rho = rho_max * torch.tanh(raw[..., 4:5])
    return torch.cat([mu, sigma, rho], dim=-1)


def bivariate_nll(pred: torch.Tensor, true_xy: torch.Tensor) -> torch.Tensor:
    """Textbook negative log-density of a bivariate Gaussian, per point: pred [..., 5], true [..., 2].

    -log p = log(2 pi) + log sx + log sy + 0.5 log(1 - rho^2)
             + (dx^2/sx^2 + dy^2/sy^2 - 2 rho dx dy/(sx sy)) / (2 (1 - rho^2))
    No clamping is needed here: the head keeps sigma >= sigma_min_m and |rho| <= rho_max < 1.
    """
    mu_x, mu_y, sigma_x, sigma_y, rho = pred.unbind(-1)
    zx = (true_xy[..., 0] - mu_x) / sigma_x
    zy = (true_xy[..., 1] - mu_y) / sigma_y
    one_minus_rho2 = 1.0 - rho * rho
    quad = (zx * zx + zy * zy - 2.0 * rho * zx * zy) / (2.0 * one_minus_rho2)
    return LOG_2PI + torch.log(sigma_x) + torch.log(sigma_y) + 0.5 * torch.log(one_minus_rho2) + quad


def trajectory_loss(pred: torch.Tensor, fut: torch.Tensor, nll_weight: float = 0.1,
                    l2_weight: float = 1.0, fut_mask: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted NLL + L2 (Euclidean distance per point), averaged over valid points."""
    nll = bivariate_nll(pred, fut)
    l2 = torch.linalg.vector_norm(fut - pred[..., 0:2], dim=-1)
    if fut_mask is None:
        nll_mean, l2_mean = nll.mean(), l2.mean()
    else:
        n_valid = fut_mask.sum().clamp_min(1.0)
        nll_mean, l2_mean = (nll * fut_mask).sum() / n_valid, (l2 * fut_mask).sum() / n_valid
    loss = nll_weight * nll_mean + l2_weight * l2_mean
    return loss, {"nll": float(nll_mean.detach()), "l2_m": float(l2_mean.detach())}


def cv_step_m(target_hist: torch.Tensor, points: int) -> torch.Tensor:
    """[B, 1, 2]: the target's displacement per model step, least-squares slope of its last `points`
    history points (the same estimate as `models.cv`); a fixed linear combination, so it exports."""
    centred = [i - (points - 1) / 2 for i in range(points)]
    weights = [c / sum(c * c for c in centred) for c in centred]
    hist = target_hist[:, -points:, :]
    # an explicit sum in a fixed order: torch and onnxruntime then round it identically (a reduction
    # may sum in any order, and this step is multiplied by up to 25 in the means)
    step = hist[:, 0:1] * weights[0]
    for i in range(1, points):
        step = step + hist[:, i:i + 1] * weights[i]
    return step


def sanitize_neighbours(nbr_hist: torch.Tensor, nbr_mask: torch.Tensor) -> torch.Tensor:
    """Zero the empty slots so whatever they hold (even NaN) cannot reach the output."""
    return torch.where(nbr_mask[..., None, None] > 0.5, nbr_hist, 0.0)


def static_dims(x: torch.Tensor, start: int = 1) -> list[int]:
    """x's sizes from dim `start` on, as Python ints.

    Reshapes are written `reshape(-1, *static_dims(...), ...)`: in an exported graph every size but
    the batch (dim 0) is then a constant, and no shape arithmetic is recorded.
    """
    return [int(d) for d in x.shape[start:]]


# ----------------------------------------------------------------------------- attention


class Dense(nn.Linear):
    """nn.Linear, exported as one 2-D product over all leading dimensions (same parameters).

    Exported, a 2-D linear layer is one Gemm with its bias fused, where a 3-D one is a MatMul then a
    broadcast Add: onnxruntime runs the encoders' [P, 16, 16] projections 1.7x faster so. Eager
    torch takes any leading dimensions itself, and the reshapes would only cost it time."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.jit.is_tracing():
            return F.linear(x, self.weight, self.bias)
        *lead, d_in = static_dims(x, 0)
        return F.linear(x.reshape(-1, d_in), self.weight, self.bias).reshape(-1, *lead[1:], self.out_features)




def sinusoidal_table(n_positions: int, d_model: int) -> torch.Tensor:
    pos = torch.arange(n_positions, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    table = torch.zeros(n_positions, d_model)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)
    return table


class MultiHeadAttention(nn.Module):
    """Multihead(Q, K, V) = concat(head_1..head_h) W^O, head_l = Attention(Q W^Q_l, K W^K_l, V W^V_l).

    Two layouts of the same products, picked by the number of queries (d_model 16, 8 heads of
    d_k = 2, so a head's product is tiny and the count of products is what costs):
      * many queries (the encoders' self-attention, teacher forcing): the heads are an axis of their
        own, Q, K, V [..., L, D] viewed as [..., H, L, d_k], one batched product per head; 1.2-1.4x
        faster in onnxruntime than masked full-width products.
      * one query (every decoding step): the heads go along the query axis, the query repeated
        once per head with the other heads' features zeroed (`head_mask`), so the scores of all
        heads are one product [H, D] x [D, Lk] and their outputs one [H, Lk] x [Lk, D], 2 products
        per target instead of 16 (bench-infer: the first-point graph's decoding step ~2x faster).
        The zeroed features add exact zeros: the same sums as the per-head products.
    A memory of one key (the decoder's self-attention at its first step) skips the softmax, exactly
    1 over one key. `keys_values` projects a memory once (K^T in the head layout [..., H, d_k, Lk],
    which reshapes for free to the full-width [..., D, Lk]; V full width [..., Lk, D]); `attend`
    serves any number of queries; `extend` appends tokens to a decoder's cache. Leading dimensions
    of queries and keys broadcast.
    """

    def __init__(self, d_model: int, n_heads: int):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.n_heads, self.d_head = n_heads, d_model // n_heads
        self.w_q = Dense(d_model, d_model)
        self.w_k = Dense(d_model, d_model)
        self.w_v = Dense(d_model, d_model)
        self.w_o = Dense(d_model, d_model)
        # [H, D]: row h is 1 on head h's features, 0 elsewhere
        head_of_feature = torch.arange(d_model) // self.d_head
        head_mask = (head_of_feature[None, :] == torch.arange(n_heads)[:, None]).float()
        self.register_buffer("head_mask", head_mask, persistent=False)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """[..., L, D] -> [..., H, L, d_k]."""
        *lead, length, _ = static_dims(x, 0)
        return x.reshape(-1, *lead[1:], length, self.n_heads, self.d_head).transpose(-2, -3)

    def keys_values(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """memory [..., Lk, D] -> (K^T [..., H, d_k, Lk], V [..., Lk, D])."""
        return self._heads(self.w_k(memory)).transpose(-1, -2), self.w_v(memory)

    @staticmethod
    def extend(kv: tuple[torch.Tensor, torch.Tensor] | None,
               new: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The keys/values of `kv`'s tokens followed by `new`'s (a decoder's KV cache)."""
        if kv is None:
            return new
        return torch.cat([kv[0], new[0]], dim=-1), torch.cat([kv[1], new[1]], dim=-2)

    def attend(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor],
               additive_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x [..., Lq, D] queries; kv from `keys_values`; additive_mask [Lq, Lk] -> [..., Lq, D]."""
        k_t, v = kv
        *lead, _, _, n_keys = static_dims(k_t, 0)
        n_queries, d_model = static_dims(x, x.dim() - 2)
        if n_keys == 1:
            # softmax over a single key is exactly 1 (a masked one would be the -inf above the
            # diagonal, which a single key never is): every query reads that key's value
            return self.w_o(v if n_queries == 1 else v.expand(*x.shape[:-2], n_queries, d_model))
        q = self.w_q(x) * (1.0 / math.sqrt(self.d_head))
        if n_queries == 1 and additive_mask is None:
            q_per_head = q * self.head_mask                                      # [..., H, D]
            scores = q_per_head @ k_t.reshape(-1, *lead[1:], d_model, n_keys)    # [..., H, Lk]
            heads = torch.softmax(scores, dim=-1) @ v                           # [..., H, D]
            return self.w_o((heads * self.head_mask).sum(dim=-2, keepdim=True))  # [..., 1, D]
        scores = self._heads(q) @ k_t                                            # [..., H, Lq, Lk]
        if additive_mask is not None:
            scores = scores + additive_mask
        heads = torch.softmax(scores, dim=-1) @ self._heads(v)                  # [..., H, Lq, d_k]
        *lead, _, _, _ = static_dims(heads, 0)
        out = heads.transpose(-2, -3).reshape(-1, *lead[1:], n_queries, self.n_heads * self.d_head)
        return self.w_o(out)

    def forward(self, x: torch.Tensor, memory: torch.Tensor,
                additive_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.attend(x, self.keys_values(memory), additive_mask)


def reference_attention(mha: MultiHeadAttention, x: torch.Tensor, memory: torch.Tensor,
                        additive_mask: torch.Tensor | None = None) -> torch.Tensor:
    """The textbook per-head computation of `mha` (for tests): x [B, Lq, D], memory [B, Lk, D]."""
    b, n_q, d_model = x.shape
    n_k = memory.shape[1]

    def split(t: torch.Tensor, n: int) -> torch.Tensor:
        return t.reshape(b, n, mha.n_heads, mha.d_head).transpose(1, 2)       # [B, H, L, dh]

    q, k, v = split(mha.w_q(x), n_q), split(mha.w_k(memory), n_k), split(mha.w_v(memory), n_k)
    scores = q @ k.transpose(-2, -1) / math.sqrt(mha.d_head)
    if additive_mask is not None:
        scores = scores + additive_mask
    heads = torch.softmax(scores, dim=-1) @ v
    return mha.w_o(heads.transpose(1, 2).reshape(b, n_q, d_model))


class FeedForward(nn.Module):
    def __init__(self, d_model: int, d_ff: int):
        super().__init__()
        self.fc1, self.fc2 = Dense(d_model, d_ff), Dense(d_ff, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(x)))


class EncoderLayer(nn.Module):
    def __init__(self, cfg: MEATPConfig):
        super().__init__()
        self.self_attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.ff = FeedForward(cfg.d_model, cfg.d_ff)
        self.ln2 = nn.LayerNorm(cfg.d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.ln1(x + self.self_attn(x, x))
        return self.ln2(x + self.ff(x))


class Encoder(nn.Module):
    """Embedding + positional encoding + encoder layers; positions [..., L, 2] -> memory [..., L, D]."""

    def __init__(self, cfg: MEATPConfig):
        super().__init__()
        self.embed = Dense(2, cfg.d_model)
        self.layers = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.n_enc_layers))
        self.register_buffer("pos_enc", sinusoidal_table(cfg.hist_len, cfg.d_model), persistent=False)
        self.pos_scale_m = cfg.pos_scale_m

    def forward(self, xy_m: torch.Tensor) -> torch.Tensor:
        x = self.embed(xy_m / self.pos_scale_m) + self.pos_enc
        for layer in self.layers:
            x = layer(x)
        return x


class MultiEncoderAttention(nn.Module):
    """concat(M_0, ..., M_N) W^M with M_i = Multihead(Q_0, K_i, V_i); empty slots' M_i = 0."""

    def __init__(self, cfg: MEATPConfig):
        super().__init__()
        self.n_nbr, self.share = cfg.n_nbr, cfg.share_nbr_encoders
        self.target_attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        n_nbr_modules = 1 if cfg.share_nbr_encoders else cfg.n_nbr
        self.nbr_attn = nn.ModuleList(
            MultiHeadAttention(cfg.d_model, cfg.n_heads) for _ in range(n_nbr_modules))
        self.w_m = Dense((cfg.n_nbr + 1) * cfg.d_model, cfg.d_model)

    def keys_values(self, target_mem: torch.Tensor, nbr_mem: torch.Tensor,
                    present: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple:
        """The K_i, V_i of every encoder, computed once per forward pass.

        Dense: nbr_mem [B, N, L, D]. Packed (`present` = (batch index, slot index) of the P
        neighbours present, shared encoders only): nbr_mem [P, L, D]."""
        # K^T [..., H, d_k, L] and V [..., H, L, d_k] of every encoder (`MultiHeadAttention.keys_values`)
        k_t, v_t = self.target_attn.keys_values(target_mem)                 # target: [B, ...]
        if present is not None:
            return (k_t, v_t, *self.nbr_attn[0].keys_values(nbr_mem), present)
        if self.share:
            k_n, v_n = self.nbr_attn[0].keys_values(nbr_mem)                # neighbours: [B*N, ...]
        else:
            kvs = [self.nbr_attn[i].keys_values(nbr_mem[:, i]) for i in range(self.n_nbr)]
            k_n = torch.stack([k for k, _ in kvs], dim=1)
            v_n = torch.stack([v for _, v in kvs], dim=1)
        return k_t, v_t, k_n, v_n, None

    def forward(self, x: torch.Tensor, kv: tuple, nbr_mask: torch.Tensor) -> torch.Tensor:
        """x [B, T, D] decoder queries -> [B, T, D]."""
        k_t, v_t, k_n, v_n, present = kv
        m_target = self.target_attn.attend(x, (k_t, v_t))                                # [B, T, D]
        if present is not None:
            # only the present neighbours' attention is computed; the empty slots' M_i stay 0
            m_present = self.nbr_attn[0].attend(x[present[0]], (k_n, v_n))                # [P, T, D]
            m_nbr = x.new_zeros(x.shape[0], self.n_nbr, *m_present.shape[1:])
            m_nbr = m_nbr.index_put(present, m_present)                                  # [B, N, T, D]
        elif self.share:
            # every slot's memory in one batch [B*N, L, D]; the slot count may be below n_nbr
            # (trailing empty slots left out by the caller: their M_i would be 0)
            n_slots, (n_queries, d_model) = nbr_mask.shape[1], static_dims(x)
            queries = x.unsqueeze(1).expand(-1, n_slots, -1, -1).reshape(-1, n_queries, d_model)
            m_nbr = self.nbr_attn[0].attend(queries, (k_n, v_n)).reshape(x.shape[0], n_slots, n_queries,
                                                                          d_model)   # [B, N, T, D]
        else:
            m_nbr = torch.stack([self.nbr_attn[i].attend(x, (k_n[:, i], v_n[:, i]))
                                 for i in range(self.n_nbr)], dim=1)
        if present is None:
            m_nbr = m_nbr * nbr_mask[:, :, None, None]
        # concat over encoders along features: [M_0 | M_1 | ... | M_N]
        m_all = torch.cat([m_target.unsqueeze(1), m_nbr], dim=1).transpose(1, 2)         # [B, T, N+1, D]
        m_cat = m_all.reshape(x.shape[0], static_dims(x)[0], -1)                          # [B, T, (N+1) D]
        # W^M's columns of the slots present in m_cat (all of them unless trailing slots were cut)
        n_in = int(m_cat.shape[-1])
        weight = self.w_m.weight if n_in == self.w_m.in_features else self.w_m.weight[:, :n_in]
        out = F.linear(m_cat.reshape(-1, n_in), weight, self.w_m.bias)                   # one Gemm
        return out.reshape(x.shape[0], static_dims(x)[0], -1)                            # [B, T, D]


class DecoderLayer(nn.Module):
    def __init__(self, cfg: MEATPConfig):
        super().__init__()
        self.self_attn = MultiHeadAttention(cfg.d_model, cfg.n_heads)
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.cross = MultiEncoderAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.ff = FeedForward(cfg.d_model, cfg.d_ff)
        self.ln3 = nn.LayerNorm(cfg.d_model)

    def forward(self, x: torch.Tensor, self_kv: tuple[torch.Tensor, torch.Tensor],
                enc_kv: tuple[torch.Tensor, ...], nbr_mask: torch.Tensor,
                causal_mask: torch.Tensor | None) -> torch.Tensor:
        """x [B, T, D] the new tokens; self_kv: the self-attention's keys/values (its `keys_values`)
        of every token up to the newest."""
        x = self.ln1(x + self.self_attn.attend(x, self_kv, causal_mask))
        x = self.ln2(x + self.cross(x, enc_kv, nbr_mask))
        return self.ln3(x + self.ff(x))


# ----------------------------------------------------------------------------- the model


class MEATP(nn.Module):
    def __init__(self, cfg: MEATPConfig):
        super().__init__()
        self.cfg = cfg
        # with shared neighbour encoders the exported graphs are traced in the packed form: a NonZero
        # of the mask and a gather feed the neighbour encoder the present neighbours only
        self.export_packed = cfg.share_nbr_encoders
        # its 25-point graph computes in float64 (`models.export`: a 5 s autoregressive extrapolation
        # amplifies float32 rounding to millimetres)
        self.export_float64_multi_point = True
        self.target_encoder = Encoder(cfg)
        n_nbr_encoders = 1 if cfg.share_nbr_encoders else cfg.n_nbr
        self.nbr_encoders = nn.ModuleList(Encoder(cfg) for _ in range(n_nbr_encoders))
        self.dec_embed = Dense(2, cfg.d_model)
        self.register_buffer("dec_pos_enc", sinusoidal_table(cfg.fut_len, cfg.d_model), persistent=False)
        self.dec_layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_dec_layers))
        self.head = Dense(cfg.d_model, 5)
        nn.init.zeros_(self.head.weight)  # start as constant velocity (with cv_prior), sigma 0.7 m
        nn.init.zeros_(self.head.bias)

    # -- encoders, once per forward
    def encode(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
               packed: bool | None = None) -> list[tuple]:
        """Run the N+1 encoders and return, per decoder layer, every encoder's (K, V).

        `packed` (default: with shared neighbour encoders) runs the neighbour encoders on the
        present neighbours only (2 of 8 slots on average in the simulated runs): the same numbers
        for a fraction of the work, in torch and in the exported graphs (a NonZero and a gather)."""
        packed = self.cfg.share_nbr_encoders if packed is None else packed
        step_m = cv_step_m(target_hist, self.cfg.cv_points)
        target_hist, nbr_hist = self._comoving(target_hist, nbr_hist, step_m)
        target_mem = self.target_encoder(target_hist)                          # [B, L, D]
        if packed and self.cfg.share_nbr_encoders:
            present = torch.nonzero(nbr_mask > 0.5, as_tuple=True)
            nbr_mem = self.nbr_encoders[0](nbr_hist[present])                  # [P, L, D]
            return [layer.cross.keys_values(target_mem, nbr_mem, present) for layer in self.dec_layers]
        nbr_hist = sanitize_neighbours(nbr_hist, nbr_mask)
        if self.cfg.share_nbr_encoders:
            nbr_mem = self.nbr_encoders[0](nbr_hist.reshape(-1, *static_dims(nbr_hist, 2)))  # [B*N, L, D]
        else:
            nbr_mem = torch.stack([enc(nbr_hist[:, i]) for i, enc in enumerate(self.nbr_encoders)], dim=1)
        return [layer.cross.keys_values(target_mem, nbr_mem) for layer in self.dec_layers]

    def _embed_dec(self, offset_m: torch.Tensor, start: int) -> torch.Tensor:
        """Decoder tokens of the points at model steps start, ..., start + t - 1, given in the frame
        of the decoder's state (`_frame_step`): offset_m [B, t, 2]."""
        t = int(offset_m.shape[1])
        return self.dec_embed(offset_m / self.cfg.pos_scale_m) + self.dec_pos_enc[start:start + t]

    def _comoving(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor,
                  step_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.cfg.comoving_inputs:
            return target_hist, nbr_hist
        n_hist = int(target_hist.shape[1])
        k = torch.arange(1 - n_hist, 1, dtype=target_hist.dtype, device=target_hist.device)
        motion = step_m * k[None, :, None]                                      # [B, L, 2]
        return target_hist - motion, nbr_hist - motion[:, None]

    def _head(self, x: torch.Tensor, mu_base_m: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        return gaussian_head(self.head(x), mu_base_m, c.mean_offset_scale_m, c.sigma_min_m, c.rho_max)

    def _steps(self, target_hist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(frame step, drift) [B, 1, 2]. The decoder works in a frame moving by `frame step` per
        model step (the constant-velocity step with `comoving_inputs`, else 0): point k of the road
        frame is offset_k + k * frame_step. The mean's prior step in that frame is `drift`
        (cv step - frame step). Carrying the small offsets (metres) rather than the positions
        (up to 150 m) through the autoregressive loop keeps float32 rounding from compounding."""
        cv = cv_step_m(target_hist, self.cfg.cv_points)
        zero = torch.zeros_like(cv)
        frame = cv if self.cfg.comoving_inputs else zero
        prior = cv if self.cfg.cv_prior else zero
        return frame, prior - frame

    # -- training: teacher forcing over all T points at once
    def forward(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
                fut: torch.Tensor, packed: bool | None = None) -> torch.Tensor:
        """Teacher-forced pred [B, T, 5]: decoder input k is point k-1 of `fut` (point 0 = (0, 0)).

        `fut` is the true future in training; passing the model's own decoded means instead gives
        the autoregressive decoding's outputs in one parallel pass (scheduled sampling, tests)."""
        enc_kv = self.encode(target_hist, nbr_hist, nbr_mask, packed)
        t = int(fut.shape[1])
        frame_step, drift = self._steps(target_hist)
        k = torch.arange(t, dtype=fut.dtype, device=fut.device)[None, :, None]  # input point index
        z_prev = torch.cat([torch.zeros_like(fut[:, :1]), fut[:, :-1]], dim=1)   # [B, T, 2]
        offset_prev = z_prev - frame_step * k
        x = self._embed_dec(offset_prev, 0)
        causal = torch.full((t, t), float("-inf"), device=fut.device).triu(1)
        for layer, kv in zip(self.dec_layers, enc_kv, strict=True):
            x = layer(x, layer.self_attn.keys_values(x), kv, nbr_mask, causal)
        pred = self._head(x, offset_prev + drift)                                # means as offsets
        return torch.cat([pred[..., 0:2] + frame_step * (k + 1), pred[..., 2:]], dim=-1)

    # -- inference: autoregressive; the encoders and their K/V once, then one query per step
    def decode(self, target_hist: torch.Tensor, nbr_hist: torch.Tensor, nbr_mask: torch.Tensor,
               horizon_points: int | None = None, packed: bool | None = None) -> torch.Tensor:
        """pred [B, horizon_points, 5], each point's mean fed back as the next decoder input."""
        horizon = self.cfg.fut_len if horizon_points is None else horizon_points
        if not 1 <= horizon <= self.cfg.fut_len:
            raise ValueError(f"horizon_points must be in 1..{self.cfg.fut_len}, got {horizon}")
        enc_kv = self.encode(target_hist, nbr_hist, nbr_mask, packed)
        frame_step, drift = self._steps(target_hist)
        offset = torch.zeros_like(target_hist[:, :1])                           # start token: t0 = (0, 0)
        # KV cache: per decoder layer, the self-attention keys/values of the tokens so far
        cache: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * len(self.dec_layers)
        outputs = []
        for step in range(horizon):
            x = self._embed_dec(offset, step)                                    # [B, 1, D]
            for li, (layer, kv) in enumerate(zip(self.dec_layers, enc_kv, strict=True)):
                cache[li] = layer.self_attn.extend(cache[li], layer.self_attn.keys_values(x))
                x = layer(x, cache[li], kv, nbr_mask, None)
            pred_step = self._head(x, offset + drift)                            # [B, 1, 5], offsets
            offset = pred_step[..., 0:2]
            outputs.append(torch.cat([offset + frame_step * (step + 1), pred_step[..., 2:]], dim=-1))
        return torch.cat(outputs, dim=1)
