"""The SIGM frequency diagnostic (the paper's last figure): spectral energy of inlier and outlier features along
the cluster-ordered scan, before SIGM (F^GL_ord) and after it (the LayerNorm output, still in scan order).

For each labelled pair and each class, the class's features are taken in scan order (n_c, D), centred per
channel, transformed with an FFT along the sequence, and their power averaged over channels; the spectrum is
resampled onto a common normalised-frequency grid (0 = constant .. 1 = Nyquist) and normalised to unit sum,
then averaged over pairs. Band ratios split the grid into equal thirds (low, mid, high).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sfmcli.side_info import item_side_features

BANDS = ("low", "mid", "high")


@dataclass
class DiagnosticConfig:
    pairs: int = 50
    stage: int = 0  # which pruning stage's SIGM (0 = the first, which sees all N)
    bins: int = 64
    label_threshold: float = 1e-4


def class_spectrum(features: np.ndarray, bins: int) -> np.ndarray | None:
    """features (n, D) in scan order -> (bins,) normalised power spectrum, or None when n < 4."""
    n = len(features)
    if n < 4:
        return None
    x = features - features.mean(0, keepdims=True)
    power = (np.abs(np.fft.rfft(x, axis=0)) ** 2).mean(1)[1:]  # drop the (zero) DC term
    if power.sum() <= 0:
        return None
    src = np.linspace(0, 1, len(power))
    out = np.interp(np.linspace(0, 1, bins), src, power)
    return out / out.sum()


def band_ratios(spectrum: np.ndarray) -> dict:
    """Share of the energy in the low, mid and high thirds of the frequency grid."""
    parts = np.array_split(spectrum, 3)
    total = spectrum.sum()
    return {name: float(p.sum() / total) for name, p in zip(BANDS, parts, strict=True)}


@torch.no_grad()
def run_diagnostic(model, dataset, cfg: DiagnosticConfig, device: torch.device, progress=None) -> dict:
    """model: an SFMambaNet with SIGM; dataset: an OANetH5 (labelled). Returns the spectra and band ratios."""
    stage = model.stages[cfg.stage]
    if stage.sigm is None:
        from sfmcli.errors import InputError

        raise InputError("these weights have no SIGM block (variant without 'sigm'); use full, sigm or all")
    spectra = {"before": {"inlier": [], "outlier": []}, "after": {"inlier": [], "outlier": []}}
    used = 0
    for i in range(min(cfg.pairs, len(dataset))):
        item = dataset[i]
        x = torch.from_numpy(item["xs"]).to(device)[None]
        data = {"x": x}
        if model.cfg.side_channels:
            side = item_side_features(model.cfg.side_info, item)
            data["side"] = torch.from_numpy(side).to(device)[None]
        diag: dict = {}
        out = model(data, diagnostics=diag)
        labels = item["ys"] < cfg.label_threshold
        if cfg.stage > 0:  # the stage's input is the previous stage's kept subset
            labels = labels[out["indices"][cfg.stage - 1][0].cpu().numpy()]
        rec = diag["sigm"][cfg.stage]
        perm = rec["perm"][0].cpu().numpy() if rec["perm"] is not None else np.arange(len(labels))
        ordered_labels = labels[perm]
        for when in ("before", "after"):
            feats = rec[when][0].double().cpu().numpy()
            for cls, mask in (("inlier", ordered_labels), ("outlier", ~ordered_labels)):
                s = class_spectrum(feats[mask], cfg.bins)
                if s is not None:
                    spectra[when][cls].append(s)
        used += 1
        if progress:
            progress(used)
    freqs = np.linspace(0, 1, cfg.bins)
    result = {"pairs": used, "stage": cfg.stage, "freqs": freqs.tolist(), "spectra": {}, "bands": {}}
    for when, by_cls in spectra.items():
        result["spectra"][when], result["bands"][when] = {}, {}
        for cls, rows in by_cls.items():
            mean = np.mean(rows, 0) if rows else np.full(cfg.bins, np.nan)
            result["spectra"][when][cls] = mean.tolist()
            result["bands"][when][cls] = band_ratios(mean) if rows else dict.fromkeys(BANDS, float("nan"))
            result["bands"][when][cls]["pairs"] = len(rows)
    return result


def plot_diagnostic(result: dict, path) -> None:
    """Three panels as in the paper: spectra before, after, and band ratios; written atomically to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sfmcli.io import atomic_write

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    f = result["freqs"]
    for ax, when in zip(axes[:2], ("before", "after"), strict=True):
        for cls, colour in (("inlier", "tab:green"), ("outlier", "tab:red")):
            ax.plot(f, result["spectra"][when][cls], color=colour, label=cls)
        ax.axvspan(0, 1 / 3, color="tab:blue", alpha=0.06)
        ax.axvspan(2 / 3, 1, color="tab:orange", alpha=0.06)
        ax.set_title(f"({'a' if when == 'before' else 'b'}) {when} SIGM")
        ax.set_xlabel("normalised frequency along the scan")
        ax.set_ylabel("normalised energy")
        ax.legend()
    ax = axes[2]
    width = 0.2
    for k, (when, cls) in enumerate([(w, c) for w in ("before", "after") for c in ("inlier", "outlier")]):
        vals = [result["bands"][when][cls][b] for b in BANDS]
        ax.bar(np.arange(3) + (k - 1.5) * width, vals, width, label=f"{cls} {when}",
               color=("tab:green" if cls == "inlier" else "tab:red"), alpha=0.45 if when == "before" else 0.9)
    ax.set_xticks(np.arange(3), BANDS)
    ax.set_title("(c) band energy ratios")
    ax.legend(fontsize=8)
    fig.suptitle(f"SIGM frequency diagnostic, stage {result['stage'] + 1}, {result['pairs']} pairs")
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
