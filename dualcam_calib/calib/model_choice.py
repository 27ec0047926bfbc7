"""Choosing one camera's lens model among the candidates of ``auto``.

The model is chosen by k-fold cross-validation over views (held-out reprojection error with
the intrinsics fixed and only the pose fitted, :func:`heldout_by_view`), not by training RMS,
which always favours the model with more parameters. The time goes to contenders:

1. every candidate's best start and quick cost (:func:`.lens_fit.best_start`) rank them, and
   those far behind the best are dropped unfitted;
2. the leader is solved in full, the other contenders with capped iterations;
3. in tie-break order (:data:`AUTO_MODELS`), a model whose training error is not below the best
   held-out error so far by the parsimony margin cannot win and is not cross-validated;
4. the first model within the parsimony margin of the best held-out error, or not worse than
   it beyond the views' sampling noise (:func:`significantly_worse`), wins; one whose fitted
   distortion folds inside the image gives way to the next.

What happened to each candidate is a :class:`Candidate` (``model_selection`` of the report
files); :func:`choose_model` returns them with the chosen fit (:class:`ModelChoice`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..errors import CalibrationError
from ..geometry.monotonic import Monotonicity, check_monotonic
from ..workers import parallel_map
from .bundle import BundleResult, Observations, bundle_adjust, free_intrinsics
from .lens_fit import (
    EXTENDS,
    Fit,
    IntrinsicsOptions,
    best_start,
    corner_weights,
    extended,
    fit_model,
    pnp_poses,
    residual_rms,
)

#: Candidate models of ``auto``, in tie-break order (see ``parsimony``): the textbook families
#: first, then the lenses outside them (a windshield's thin prism, a tilted sensor, a
#: decentred fisheye)
AUTO_MODELS = ("opencv-radtan", "opencv-fisheye", "opencv-rational", "opencv-thinprism",
               "opencv-tilted", "fisheye-radtan-thinprism")
#: an extension of another model (:data:`.lens_fit.EXTENDS`) starts from the other's quick
#: solve and is solved only when its extra terms fit more than noise there
#: (:func:`_extension_idle`): a lens inside the smaller family costs no time
EXTENSION_F = 4.0
#: the order the quick costs of ``auto`` are taken in (see _quick_costs); an extension after
#: the model it extends
_QUICK_ORDER = {"opencv-fisheye": 0, "opencv-rational": 1, "opencv-radtan": 2, "opencv-thinprism": 3,
                "opencv-tilted": 4, "fisheye-radtan-thinprism": 5}
#: held-out error per view: view index -> (sum of squared corner errors, px^2; corners)
ByView = dict[int, tuple[float, int]]


@dataclass(frozen=True)
class Candidate:
    """What the model choice did with one lens model (one entry of ``model_selection``).

    ``error``: why the model could not be fitted at all (then nothing else is set). Otherwise
    ``quick_p90_px`` its quick cost and ``n_params`` its intrinsics; ``solve`` how it was solved
    ("full", "capped at N iterations", "full (chosen)"; None when dropped before its solve);
    ``train_rms_px`` and ``outlier_share`` of that solve; ``heldout_rms_px`` its cross-validated
    error (None when not cross-validated); ``skipped`` why it was not, or why it lost;
    ``chosen_because`` set when it won without the lowest held-out error.
    """

    quick_p90_px: float | None = None
    n_params: int | None = None
    solve: str | None = None
    train_rms_px: float | None = None
    outlier_share: float | None = None
    heldout_rms_px: float | None = None
    skipped: str | None = None
    chosen_because: str | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The entry as the report files hold it (keys absent where not set; ``heldout_rms_px``
        always present, null when not cross-validated)."""
        if self.error is not None:
            return {"error": self.error}
        out: dict[str, Any] = {"quick_p90_px": self.quick_p90_px, "n_params": self.n_params}
        if self.solve is not None:
            out["solve"] = self.solve
        if self.train_rms_px is not None:
            out.update(train_rms_px=self.train_rms_px, outlier_share=self.outlier_share)
        out["heldout_rms_px"] = self.heldout_rms_px
        if self.skipped is not None:
            out["skipped"] = self.skipped
        if self.chosen_because is not None:
            out["chosen_because"] = self.chosen_because
        return out


def selection_to_dict(selection: Mapping[str, Candidate]) -> dict[str, dict[str, Any]]:
    """``model_selection`` of the report files: model -> :meth:`Candidate.to_dict`."""
    return {model: c.to_dict() for model, c in selection.items()}


@dataclass(frozen=True, eq=False)
class ModelChoice:
    """What :func:`choose_model` decided: the chosen ``model`` and its ``fit`` (solved in full),
    every candidate's entry (in the order they were taken up) and the chosen distortion's
    monotonicity (not ``ok`` only when no other candidate was left)."""

    model: str
    fit: Fit
    candidates: Mapping[str, Candidate]
    monotonic: Monotonicity
    #: the chosen fit's held-out error per view (:func:`heldout_by_view`) on the corners
    #: ``tested`` (M,) every candidate was scored on
    heldout: ByView | None = None
    tested: np.ndarray | None = None


# ------------------------------------------------------------------ held-out error
def heldout_by_view(obs: Observations, opt: IntrinsicsOptions, full_fit: Fit,
                    max_iter: int = 200, tested: np.ndarray | None = None
                    ) -> ByView | None:
    """Held-out reprojection error per view (k-fold over views, intrinsics fixed): view index
    -> (sum of squared corner errors, px^2; corners); None when a fold fails.

    Each fold refits the model on the other views (one bundle adjustment from the full fit,
    on the full fit's inliers and weights), then fits only the pose of each held-out view; the
    folds run on both cores. ``tested`` (M,): the corners scored (default: the fit's own
    inliers). Models are compared on the same corners, so that one which set aside the views
    it cannot fit (a perspective model on a fisheye's edges) is scored on them too.
    """
    tested = full_fit.inlier if tested is None else tested
    views = np.unique(obs.view[tested])
    order = np.random.default_rng(opt.seed).permutation(views)
    k = min(opt.folds, views.size // 2)
    if k < 2:
        return None

    def fold(i: int) -> ByView | None:
        is_test = np.isin(obs.view, order[i::k])
        train_keep = ~is_test & full_fit.inlier
        train_views = np.unique(obs.view[train_keep])
        try:
            res = bundle_adjust(full_fit.camera, full_fit.rvecs[train_views],
                                full_fit.tvecs[train_views], obs.subset(train_keep),
                                weights=full_fit.weights[train_keep], max_nfev=max_iter,
                                sag_m=full_fit.sag_m, fit_sag=full_fit.sag_m is not None)
            test_keep = is_test & tested
            test = obs.subset(test_keep)
            rv, tv = pnp_poses(res.camera, test)
            held = bundle_adjust(res.camera, rv, tv, test, fix_intrinsics=True,
                                 weights=corner_weights(obs, opt.sigma_floor_px)[test_keep],
                                 sag_m=res.sag_m)
        except (CalibrationError, np.linalg.LinAlgError, ValueError):
            return None
        views = obs.view[test_keep]
        sq = np.sum(held.residuals * held.residuals, axis=1)
        return {int(v): (float(sq[views == v].sum()), int((views == v).sum()))
                for v in np.unique(views)}

    parts = parallel_map(fold, list(range(k)))
    if not parts or any(p is None for p in parts):
        return None
    return {v: e for p in parts for v, e in p.items()}


def significantly_worse(a: ByView, b: ByView, z: float = 2.0) -> bool:
    """Is held-out error ``a`` worse than ``b`` beyond its sampling noise?

    A paired comparison over the views both were tested on: per view, the difference of the
    mean squared errors; worse when their mean exceeds ``z`` standard errors (views, not
    corners, are the independent samples: a view's corners share its pose and its board).
    """
    common = sorted(set(a) & set(b))
    if len(common) < 4:
        return True
    d = np.array([a[v][0] / a[v][1] - b[v][0] / b[v][1] for v in common])
    return float(d.mean()) > z * float(d.std(ddof=1)) / np.sqrt(d.size)


# ------------------------------------------------------------------ the choice
def choose_model(obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
                 check_first_fit: Callable[[Fit], object] | None = None) -> ModelChoice:
    """Fit the candidates of ``opt.model`` (all of :data:`AUTO_MODELS` for ``auto``) and choose
    one (see the module docstring).

    ``check_first_fit`` sees the first fit that succeeds, before any other is solved (the stage
    refuses a degenerate capture there: the poses of one fit tell, the other models would
    agree). With a single candidate its errors propagate; with several a candidate that fails
    is recorded and the others go on.
    """
    models = AUTO_MODELS if opt.model == "auto" else (opt.model,)
    quick, failed = _quick_costs(models, obs, size, opt)
    lead, fits, entries = _fit_contenders(models, quick, obs, size, opt, check_first_fit)
    selection = {**failed, **entries}
    if not fits:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(
            c.error for c in selection.values() if c.error is not None))
    contest = _Contest(obs, opt, lead, fits, selection)
    reserve = contest.score(models)
    fitted = [m for m in models if m in fits and selection[m].heldout_rms_px is not None
              and np.isfinite(selection[m].heldout_rms_px)]
    if not fitted:
        raise CalibrationError("held-out validation failed for every model")
    while True:
        chosen = contest.pick(models, fitted)
        if chosen != lead and selection[chosen].solve != "full (chosen)":
            # it was solved with capped iterations: now in full
            fits[chosen] = fit_model(chosen, obs, size, opt, initial=quick[chosen][1])
            selection[chosen] = replace(selection[chosen], solve="full (chosen)")
        # a real lens does not fold: a model whose fitted distortion folds inside the image
        # fits the corners by an extrapolation no lens makes (an over-parameterised rational
        # model on central views); the next candidate is taken while one is left
        mono = check_monotonic(fits[chosen].camera)
        if mono.ok:
            break
        for model in reserve:  # the winner is out: those left aside compete now
            if np.isfinite(contest.measure(model)):
                fitted.append(model)
        reserve.clear()
        if len(fitted) == 1:
            break
        selection[chosen] = replace(selection[chosen], chosen_because=None, skipped=(
            f"its distortion folds inside the image (near {mono.to_dict()['fold_at_px']} px): "
            "no lens does"))
        fitted.remove(chosen)
    return ModelChoice(chosen, fits[chosen], selection, mono, contest.by_view.get(chosen),
                       fits[contest.least].inlier)


def _quick_costs(models: Sequence[str], obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions
                 ) -> tuple[dict[str, tuple[float, BundleResult]], dict[str, Candidate]]:
    """Every candidate's best start: model -> (quick cost, short solve), and the entries of the
    candidates that have none (with their error).

    They rank the candidates, and the ones far behind are dropped before any full solve. The
    models that bend the most go first: a perspective model is then tried past its first start
    only while it is not far behind (on a fisheye it never converges, start after start).
    """
    quick: dict[str, tuple[float, BundleResult]] = {}
    failed: dict[str, Candidate] = {}
    for model in sorted(models, key=lambda m: _QUICK_ORDER.get(m, len(_QUICK_ORDER))):
        best_so_far = min((c for c, _ in quick.values()), default=float("inf"))
        base = EXTENDS.get(model) if len(models) > 1 else None
        if base is not None and base not in quick:
            continue  # the model it extends could not even start: nor can it
        try:
            quick[model] = best_start(
                model, obs, size, others=tuple(r.camera for _, r in quick.values()),
                give_up_above=opt.drop_factor * best_so_far,
                start=None if base is None else extended(quick[base][1].camera, model))
        except CalibrationError as exc:
            if len(models) == 1:
                raise
            failed[model] = Candidate(error=str(exc))
    if not quick:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(
            str(c.error) for c in failed.values()))
    return quick, failed


def _fit_contenders(models: Sequence[str], quick: Mapping[str, tuple[float, BundleResult]],
                    obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
                    check_first_fit: Callable[[Fit], object] | None
                    ) -> tuple[str, dict[str, Fit], dict[str, Candidate]]:
    """(the leader, the fits, every ranked candidate's entry) from the quick costs.

    The leader, the first model (tie-break order) whose quick cost is about the best, is solved
    in full, the other contenders with ``opt.loser_max_iter`` iterations; a candidate whose
    quick cost is above ``opt.drop_factor`` times the best is dropped unfitted.
    """
    q_best = min(c for c, _ in quick.values())
    lead = next(m for m in models if m in quick and quick[m][0] <= 1.1 * q_best)
    fits: dict[str, Fit] = {}
    entries: dict[str, Candidate] = {}
    for model in [lead] + [m for m in models if m in quick and m != lead]:
        cost, start = quick[model]
        entry = Candidate(quick_p90_px=cost, n_params=int(free_intrinsics(model).size))
        if cost > opt.drop_factor * q_best:
            entries[model] = replace(entry, skipped=(
                f"dropped before its solve: quick 90th-percentile error {cost:.3g} px, above "
                f"{opt.drop_factor:g}x the best ({q_best:.3g} px)"))
            continue
        base = EXTENDS.get(model) if len(models) > 1 else None
        if base is not None and model != lead and (why := _extension_idle(model, base, quick)):
            entries[model] = replace(entry, skipped=f"dropped before its solve: {why}")
            continue
        try:
            fits[model] = fit_model(model, obs, size, opt, initial=start,
                                    max_iter=200 if model == lead else opt.loser_max_iter)
        except CalibrationError as exc:
            if len(models) == 1:
                raise
            entries[model] = Candidate(error=str(exc))
            continue
        entries[model] = replace(entry, solve="full" if model == lead
                                 else f"capped at {opt.loser_max_iter} iterations")
        if len(fits) == 1 and check_first_fit is not None:
            check_first_fit(fits[model])
    return lead, fits, entries


def _extension_idle(model: str, base: str, quick: Mapping[str, tuple[float, BundleResult]]) -> str:
    """Why the extra terms of ``model`` over ``base`` are not worth a solve, or "".

    The nested models' F statistic over their quick solves, ``((S_base - S_model) / dp) /
    (S_model / (n - p))`` (S the residual sums of squares, n the residuals, p and dp the
    parameters and the extra ones; ~1 when the extra terms fit only noise), must exceed
    :data:`EXTENSION_F`: a screen for the held-out test, which decides. A p90 error cannot
    tell: a thin prism the radtan model misses moves the projection 0.05 px while the noise
    leaves the error's tail as it was. And it must beat the best model of the families too
    (a fisheye's extension against radtan on a perspective lens).
    """
    def rss(name: str) -> tuple[float, int]:
        r = quick[name][1].residuals
        r = r[np.all(np.isfinite(r), axis=1)]
        return float(np.sum(r * r)), r.size

    s_b, _ = rss(base)
    s_m, n = rss(model)
    rival = min((m for m in quick if m not in EXTENDS), key=lambda m: rss(m)[0])
    dp = int(free_intrinsics(model).size - free_intrinsics(base).size)
    p = int(quick[model][1].jac.shape[1])
    f = (s_b - s_m) / dp / max(s_m / max(n - p, 1), 1e-300)
    if f < EXTENSION_F:
        return (f"its {dp} terms beyond {base} fit nothing but noise in the quick solve "
                f"(F = {f:.2f} < {EXTENSION_F:g})")
    if rival != base and s_m >= rss(rival)[0]:
        return f"it fits no better than {rival} in the quick solve"
    return ""


class _Contest:
    """The fitted candidates' held-out errors, measured as the choice needs them (each costs
    ``opt.folds`` refits), and the parsimonious pick among them. ``fits`` and ``selection`` are
    the caller's, updated in place."""

    def __init__(self, obs: Observations, opt: IntrinsicsOptions, lead: str, fits: dict[str, Fit],
                 selection: dict[str, Candidate]) -> None:
        self.obs, self.opt, self.lead, self.fits, self.selection = obs, opt, lead, fits, selection
        self.shares = {m: float(1 - f.inlier.mean()) for m, f in fits.items()}
        # models are compared on the same corners, those of the model that rejected the fewest
        self.least = min(self.shares, key=self.shares.__getitem__)
        self.by_view: dict[str, ByView | None] = {}

    def measure(self, model: str) -> float:
        """Cross-validate ``model``: its held-out RMS error, px (inf when a fold failed)."""
        self.by_view[model] = held = heldout_by_view(
            self.obs, self.opt, self.fits[model],
            max_iter=200 if model == self.lead else self.opt.loser_max_iter,
            tested=self.fits[self.least].inlier)
        rms = float("inf")
        if held:
            sq, n = np.array(list(held.values())).T
            rms = float(np.sqrt(sq.sum() / n.sum()))
        self.selection[model] = replace(self.selection[model], heldout_rms_px=rms, skipped=None)
        return rms

    def score(self, models: Sequence[str]) -> list[str]:
        """Training error and outlier share of every fitted model; held-out error of each that
        can win. Returns the models left aside (they cannot win unless the winner folds).

        In tie-break order: a later model wins only with a held-out error below the best so far
        by the parsimony margin, so one whose *training* error is not below that cannot win
        (held-out error is not below training error) and is not cross-validated.
        """
        best_held = float("inf")
        reserve: list[str] = []
        for model in (m for m in models if m in self.fits):
            fit = self.fits[model]
            train = residual_rms(fit.residuals[fit.inlier])
            self.selection[model] = replace(self.selection[model], train_rms_px=train,
                                            outlier_share=self.shares[model])
            if train >= best_held / (1 + self.opt.parsimony):
                self.selection[model] = replace(self.selection[model], heldout_rms_px=None, skipped=(
                    "training error not below the best held-out error by the parsimony margin: "
                    "it cannot win"))
                reserve.append(model)
            else:
                best_held = min(best_held, self.measure(model))
        return reserve

    def pick(self, models: Sequence[str], fitted: Sequence[str]) -> str:
        """The parsimonious choice among the cross-validated ``fitted``.

        The first of ``models`` (radtan, the conventional model of a perspective lens; then
        fisheye; then rational) whose held-out error is within (1 + parsimony) of the best, or
        not worse than it beyond the views' sampling noise (with few views a model with more
        coefficients can win by chance, and then extrapolates what it cannot identify).
        """
        held = {m: self.selection[m].heldout_rms_px for m in fitted}
        best_model = min(fitted, key=held.__getitem__)
        best = held[best_model]
        margin = best * (1 + self.opt.parsimony)
        chosen = next(m for m in models if m in fitted and (
            held[m] <= margin or not significantly_worse(self.by_view[m], self.by_view[best_model])))
        if chosen != best_model and held[chosen] > margin:
            self.selection[chosen] = replace(self.selection[chosen], chosen_because=(
                f"held-out error within the views' sampling noise of {best_model}'s, with fewer "
                "coefficients"))
        return chosen
