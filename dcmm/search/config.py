"""Search settings: :class:`SearchConfig`, the named methods, and :func:`method_config`, the one place
that turns a method name plus a user's settings into a config.

Every setting is declared once, as a field of :class:`SearchConfig` whose :class:`Option` says how
users reach it: its help text, the smallest valid value, the most one editor request may ask for.
The command line's flags (:mod:`dcmm.cli`) and the editor API's request fields
(:mod:`dcmm.server.searchfields`) are both derived from these declarations, so a new setting is added
here and nowhere else.

Each field means one thing. Two settings that users know from the paper and the editor are budgets
over several fields rather than fields of their own (:data:`BUDGETS`):

    max_iter   the most iterations of any one stage: CMA-ES runs that many generations (or fewer, where
               the method or the user sets ``generations``), and the Adam steps on z and on the detail
               code are cut to it;
    restarts   the starts of the method's search: ``cma_runs`` for CMA-ES, ``gradient_starts`` for Adam.
"""
from __future__ import annotations

import typing
from dataclasses import dataclass, field, fields, replace
from typing import Any

from dcmm.errors import InputError

SEED_MAX = 2**32 - 1  # numpy's seeds are unsigned 32-bit integers


@dataclass(frozen=True)
class Option:
    """How one search setting reaches users (the flag ``--name-with-dashes`` and the request field ``name``)."""

    help: str  # one line: the flag's --help and the request field's description
    low: float | None = None  # smallest valid value (None: any number)
    above: bool = False  # the value must be greater than ``low`` (a step size or a rate), not equal to it
    most: float | None = None  # the largest value one editor request may ask for: bounds its work (the CLI has none)
    cli_most: float | None = None  # the CLI's bound, only where the value sizes one batch in memory (not its time)
    http_low: float | None = None  # the editor's own minimum, where it is stricter than ``low``
    http_default: Any = None  # the default the editor API states (None: the method's own value)
    choices: tuple[str, ...] = ()  # the values a text setting may take
    aliases: tuple[str, ...] = ()  # older spellings of the flag, which keep working
    negation: str = ""  # a switch that is on by default is turned off as this option (ordered -> any_order)
    negation_help: str = ""  # the help of that negation


def setting(default, help: str, **option) -> Any:
    """A :class:`SearchConfig` field with its :class:`Option`."""
    return field(default=default, metadata={"option": Option(help, **option)})


@dataclass
class SearchConfig:
    """Settings of a key-pose search. The defaults are the paper's method (one CMA-ES run); each named
    method (:data:`METHODS`) changes some of them. ``max_iter`` and ``restarts`` are budgets, not fields:
    see the module docstring."""

    # -- CMA-ES (Hansen & Ostermeier 1996): the paper's optimiser
    popsize: int = setting(10, "CMA-ES population (paper: 10)", low=2, http_low=4, most=64, cli_most=512)
    sigma: float = setting(1.0, "CMA-ES initial step size (paper: 1.0)", low=0, above=True, most=10)
    generations: int = setting(1000, "CMA-ES generations at most (paper: 1000)", low=1, most=2000)
    cma_runs: int = setting(1, "CMA-ES runs evaluated as one generator batch per generation; the best wins",
                            low=1, most=8, cli_most=32)
    diagonal: bool = setting(False, "CMA-ES with a diagonal covariance (scales to the 3840-dim baseline code)")
    # -- Adam on z through the differentiable generator, instead of or after CMA-ES
    gradient_steps: int = setting(0, "> 0: Adam steps on z instead of CMA-ES (0: CMA-ES)", low=0, most=2000,
                                  aliases=("--grad-steps",))
    gradient_starts: int = setting(1, "latents the Adam search on z starts from, optimised as one batch",
                                   low=1, most=8, cli_most=256)
    screen: int = setting(0, "random latents screened in one batch; the best are the starts (0 = off)",
                          low=0, most=4096, cli_most=16384)
    refine_steps: int = setting(0, "Adam steps on z after CMA-ES (0 = off)", low=0, most=500, aliases=("--refine",))
    refine_lr: float = setting(0.02, "Adam learning rate on z (gradient search and refinement)", low=0, above=True,
                               most=10)
    # -- detail refinement: Adam on a stage-4 detail code once z is found
    detail_steps: int = setting(0, "Adam steps on the generator's stage-4 detail code after z is found (0 = off)",
                                low=0, most=500)
    detail_weight: float = setting(200.0, "weight of the detail code's mean square (larger stays closer to G(z))",
                                   low=0, most=1e6)  # 200: keys met closer at the realism of G(z) (keypose.py)
    detail_lr: float = setting(0.05, "Adam learning rate on the detail code", low=0, above=True, most=10)
    detail_accel: float = setting(100.0, "weight of the change in frame-to-frame acceleration the detail code "
                                         "may add (keeps the edit as smooth as G(z))", low=0, most=1e6)
    # -- when to stop
    tol: float = setting(0.01, "stop once the objective falls below this (paper: about 0.01)", low=0, most=100,
                         http_default=0.01)
    patience: int = setting(0, "> 0: stop when the best error improved less than min_improvement over this many "
                               "iterations (0 = paper: tol or the iteration cap)", low=0, most=2000)
    min_improvement: float = setting(0.01, "relative improvement that counts as progress (with patience)",
                                     low=0, most=1)
    max_seconds: float = setting(0.0, "stop with the best result so far after this many seconds (0 = no limit)",
                                 low=0, most=600)  # off: a search's result must not depend on the machine's speed
    # -- the objective
    weighting: str = setting("normalised", "objective in the [-1, 1] feature space (the paper's) or as RMS degrees",
                             choices=("normalised", "degrees"), http_default="normalised")
    prior: float = setting(1e-3, "weight of (|z| - sqrt(N))^2, which keeps z near the latent sphere", low=0, most=10,
                           http_default=1e-3)
    position_weight: float = setting(0.05, "objective units per cm of a joint-position key (20 cm ~ 1)",
                                     low=0, most=1000)
    ordered: bool = setting(True, "free keys land at increasing frames in the order given, never on a timed "
                                  "key's frame (the default)",
                            negation="any_order", negation_help="keys may land at any frames, each at its nearest "
                                                                "(the paper's objective); default: in the order given")
    seed: int = setting(0, "random seed (same seed, same result)", low=0, most=SEED_MAX, http_default=0)

    @property
    def budget(self) -> int:
        """The most iterations a search with these settings reports: CMA-ES generations and refinement
        steps, or Adam steps on z; then detail steps."""
        first = self.gradient_steps if self.gradient_steps else self.generations + self.refine_steps
        return first + self.detail_steps

    def check(self, decoder) -> None:
        """InputError unless a search with these settings can run on ``decoder`` (a :class:`dcmm.models.Decoder`)."""
        if self.gradient_steps and self.gradient_starts < 1:
            raise InputError(f"gradient_starts must be at least 1, not {self.gradient_starts}")
        if not self.gradient_steps and (self.cma_runs < 1 or self.generations < 1):
            raise InputError(f"cma_runs and generations must be at least 1 (got {self.cma_runs} and "
                             f"{self.generations})")
        if self.detail_steps and decoder.detail_shape is None:
            raise InputError("detail refinement needs the DCMM generator in PyTorch (this decoder has no detail "
                             "code): set detail_steps=0 (--detail-steps 0) or use --method fast")


# The budgets of the module docstring: options over several fields.
BUDGETS: dict[str, Option] = {
    "max_iter": Option("the most iterations of each stage: CMA-ES generations, Adam steps on z (a search or a "
                       "refinement), detail steps",
                       low=1, most=2000, http_default=300),
    "restarts": Option("starts of the method's search: batched CMA-ES runs or Adam starts; the best wins",
                       low=1, most=8, cli_most=32),
}

# Named search methods (benchmarks/keypose.py measures each; README has the table). "precise" is the
# default: in under a second it meets keys closer than retrieval from the training set, with realism
# and smoothness of "fast" (which met them better than the paper's single CMA-ES run in 1/7 its time).
METHODS: dict[str, dict] = {
    "fast": dict(screen=512, gradient_steps=100, gradient_starts=4, refine_lr=0.05),  # screened starts + Adam
    "paper": dict(),  # one CMA-ES run: population 10, sigma 1, up to 1000 iterations
    "restarts": dict(cma_runs=4),  # 4 CMA-ES runs, one generator batch per generation
    "refine": dict(refine_steps=100),  # CMA-ES, then 100 Adam steps
    "gradient": dict(gradient_steps=300, gradient_starts=4),  # Adam alone from 4 random starts
    "precise": dict(screen=512, gradient_steps=60, gradient_starts=4, refine_lr=0.05, detail_steps=60),  # fast + detail
}
DEFAULT_METHOD = "precise"  # of search_keys, compose, the CLI and the editor alike
METHOD_HELP = ("search method: precise = best of 512 random latents, Adam on z from the 4 best, then Adam on the "
               "generator's detail code (default; measured in benchmarks/keypose.py); fast = the same without the "
               "detail code; paper = one CMA-ES run; restarts, refine, gradient. The options below override the "
               "method's settings")


def method_config(method: str = DEFAULT_METHOD, *, max_iter: int | None = None, restarts: int | None = None,
                  **settings) -> SearchConfig:
    """The SearchConfig of a named method with the user's settings on top, then the budgets
    ``max_iter`` and ``restarts`` (module docstring) applied."""
    if method not in METHODS:
        raise InputError(f"unknown search method {method!r}; choose from {sorted(METHODS)}")
    unknown = set(settings) - {f.name for f in fields(SearchConfig)}
    if unknown:
        raise InputError(f"unknown search settings {sorted(unknown)}; SearchConfig has "
                         f"{[f.name for f in fields(SearchConfig)]}")
    chosen = METHODS[method] | settings
    cfg = SearchConfig(**chosen)
    if restarts is not None:
        starts = "gradient_starts" if cfg.gradient_steps else "cma_runs"
        if starts not in settings:
            cfg = replace(cfg, **{starts: restarts})
    if max_iter is not None:
        generations = min(cfg.generations, max_iter) if "generations" in chosen else max_iter
        cfg = replace(cfg, generations=generations, gradient_steps=min(cfg.gradient_steps, max_iter),
                      refine_steps=min(cfg.refine_steps, max_iter), detail_steps=min(cfg.detail_steps, max_iter))
    return cfg


@dataclass(frozen=True)
class OptionSpec:
    """One option as the CLI and the editor API present it."""

    name: str  # the request field; with dashes, the flag
    type: type  # int, float, bool or str
    option: Option


CMA_ONLY = ("popsize", "sigma", "generations", "cma_runs", "diagonal", "refine_steps")  # no effect with Adam on z


def search_options() -> list[OptionSpec]:
    """Every search option: the budgets, then the fields of :class:`SearchConfig` in order."""
    hints = typing.get_type_hints(SearchConfig)
    out = [OptionSpec(name, int, opt) for name, opt in BUDGETS.items()]
    return out + [OptionSpec(f.name, hints[f.name], f.metadata["option"]) for f in fields(SearchConfig)]


def config_from_options(method: str, values: typing.Mapping[str, Any], decoder=None) -> SearchConfig:
    """The config of ``method`` with the options a user gave: ``values`` maps option names (and
    negations such as ``any_order``) to values, None where not given (the CLI's parsed flags, an editor
    request). For a decoder without a detail code (the Motion Manifold baseline), the method's detail
    steps are off unless asked for."""
    given: dict[str, Any] = {}
    for spec in search_options():
        value = values.get(spec.name)
        if spec.option.negation and values.get(spec.option.negation):
            if value:
                raise InputError(f"{spec.name} and {spec.option.negation} contradict each other: give one")
            value = False
        if value is not None:
            given[spec.name] = value
    if decoder is not None and decoder.detail_shape is None and "detail_steps" not in given:
        given["detail_steps"] = 0
    cfg = method_config(method, **given)
    unused = [n for n in CMA_ONLY if values.get(n) not in (None, False)] if cfg.gradient_steps else []
    if unused:  # a flag given and silently without effect reads as if it had one
        raise InputError(f"{', '.join(unused)} set the CMA-ES search, which method {method!r} does not run (it "
                         f"searches with Adam, gradient_steps {cfg.gradient_steps}): choose method paper, restarts "
                         "or refine, or set gradient_steps 0")
    return cfg
