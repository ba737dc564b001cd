"""The hyperparameters of RCQL, CQL and BC: one table of types and ranges from which every check is derived.

The constructors (:class:`rcql_sb3.RCQL`, :class:`rcql_sb3.BC`) check their arguments against it before
anything is built, and ``rcql-train`` checks a resolved config entry (``zoo_configs`` plus ``-params``)
against it before it builds a model or writes a run folder, so a bad value fails at once with a
message that names the parameter, the value and what is allowed, instead of minutes later inside
training.

Example: ``check_hyperparams("rcql", {"cql_alpha": -1.0})`` raises :class:`HyperparameterError`
``hyperparameter cql_alpha=-1.0 is invalid: cql_alpha must be a number >= 0``.
"""

from __future__ import annotations

import difflib
import inspect
import math
import numbers
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from rcql_sb3.stacklevel import user_stacklevel

__all__ = [
    "HYPERPARAMETERS",
    "COMPILE_MODES",
    "PENALTY_FORMS",
    "PRECISIONS",
    "Hyperparameter",
    "HyperparameterError",
    "UnsupportedSpaceError",
    "check_env",
    "check_hyperparams",
    "check_keywords",
    "check_policy",
    "check_policy_kwargs",
    "check_load_keywords",
    "check_method_keywords",
    "hyperparameters",
]

PRECISIONS = ("fp32", "bf16")
PENALTY_FORMS = ("weighted", "logits_mean")
# torch.compile modes that RCQL(compile=...) accepts besides True/False
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


class HyperparameterError(ValueError):
    """A hyperparameter of the wrong type or outside its range (the message names it, its value and what
    is allowed)."""


class UnsupportedSpaceError(ValueError):
    """An env whose action space the algorithm cannot act in (RCQL, CQL and BC need a continuous Box)."""


@dataclass(frozen=True)
class Hyperparameter:
    """
    One row of the table: what a hyperparameter may be.

    :param name: The constructor argument (or config key).
    :param kind: ``float`` (any real number; ints are accepted), ``int``, ``bool``, ``str`` or ``dict``.
    :param low: Lower bound of a number (None: unbounded).
    :param high: Upper bound of a number (None: unbounded).
    :param low_open: The lower bound itself is excluded.
    :param high_open: The upper bound itself is excluded.
    :param choices: For ``str``: the allowed values; for a number or a bool: strings allowed besides
        them (``"auto"``, a ``torch.compile`` mode).
    :param pattern: A regular expression that further allowed strings match in full, with how to
        say it (``(r"auto_...", "'auto_<initial value>'")``).
    :param nullable: None is allowed.
    :param schedule: A callable (an SB3 schedule of the remaining progress) is allowed.
    :param algos: The algorithms that take it (``"rcql"``, also for CQL, and ``"bc"``).
    :param config_only: A key of a config entry that is not a constructor argument (``n_timesteps``).
    """

    name: str
    kind: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    pattern: tuple[str, str] | None = None
    nullable: bool = False
    schedule: bool = False
    algos: tuple[str, ...] = ("rcql",)
    config_only: bool = False

    def allowed(self) -> str:
        """:return: what the value may be, in words (``"a number in (0, 1]"``)."""
        if self.kind is bool:
            parts = ["True", "False", *(repr(c) for c in self.choices)] if self.choices else ["True or False"]
        elif self.kind is str and self.choices:
            parts = ["one of " + ", ".join(repr(c) for c in self.choices)]
        elif self.kind is str:
            parts = ["a string"]
        elif self.kind is dict:
            parts = ["a dict"]
        else:
            parts = [("an integer" if self.kind is int else "a number") + self._range()]
            parts += [repr(c) for c in self.choices]
            if self.pattern is not None:
                parts.append(self.pattern[1])
        if self.schedule:
            parts.append(
                "a schedule (a callable of the remaining progress; in a config 'lin_<initial value>')"
            )
        if self.nullable:
            parts.append("None")
        return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]

    def _range(self) -> str:
        low, high = _fmt(self.low), _fmt(self.high)
        if self.low is not None and self.high is not None:
            return f" in {'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"
        if self.low is not None:
            return f" {'>' if self.low_open else '>='} {low}"
        if self.high is not None:
            return f" {'<' if self.high_open else '<='} {high}"
        return ""

    def check(self, value: Any, coerce: bool = False) -> Any:
        """
        :param value: The value to check.
        :param coerce: Turn a whole float into an int where an int belongs (``1e4`` from a config or
            ``-params``).
        :return: the value (an int for a whole float with ``coerce``).
        :raises HyperparameterError: when the value is not allowed.
        """
        if value is None and self.nullable:
            return value
        if self.schedule and callable(value):
            return value
        if isinstance(value, str) and (
            value in self.choices or (self.pattern is not None and re.fullmatch(self.pattern[0], value))
        ):
            return value
        if self.kind is bool:
            if isinstance(value, bool):
                return value
        elif self.kind is dict:
            if isinstance(value, Mapping):
                return value
        elif self.kind is str:
            if isinstance(value, (str, os.PathLike)) and not self.choices:
                return value
        elif isinstance(value, numbers.Real) and not isinstance(value, bool):
            if self.kind is int and not isinstance(value, numbers.Integral):
                if coerce and float(value).is_integer():
                    value = int(value)
                else:
                    self._fail(value)
            if math.isfinite(value) and self._in_range(value):
                return value
        self._fail(value)

    def _in_range(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return not (self.high is not None and (value >= self.high if self.high_open else value > self.high))

    def _fail(self, value: Any) -> None:
        hint = ""
        if isinstance(value, str) and self.kind in (int, float):
            try:
                float(value)
            except ValueError:
                pass
            else:
                if re.search(r"[eE]", value):
                    # YAML 1.1 (PyYAML) reads 1e-3 as a string: it needs a dot, 1.0e-3, or rl-zoo's !!float
                    hint = f" (YAML read {value} as text: write !!float {value}, as rl-zoo's configs do)"
                else:
                    hint = f" (got the string {value!r}: write the number {value}, without quotes)"
        raise HyperparameterError(
            f"hyperparameter {self.name}={value!r} is invalid: {self.name} must be {self.allowed()}{hint}"
        )


def _fmt(x: float | None) -> str:
    if x is None:
        return ""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


_BOTH = ("rcql", "bc")
_POSITIVE = {"low": 0.0, "low_open": True}
_FRACTION = {"low": 0.0, "high": 1.0, "low_open": True}  # (0, 1]

# The table. Bounds are those where the algorithm is defined, not those that are sensible.
HYPERPARAMETERS: dict[str, Hyperparameter] = {
    p.name: p
    for p in (
        # keys of a config entry that the CLI takes, not the constructor
        Hyperparameter("n_timesteps", int, low=1, algos=_BOTH, config_only=True),
        Hyperparameter("policy", str, choices=("MlpPolicy",), algos=_BOTH, config_only=True),
        Hyperparameter("dataset", str, nullable=True, algos=_BOTH, config_only=True),
        Hyperparameter("env", str, nullable=True, algos=_BOTH, config_only=True),
        # the online fine-tuning block (checked key by key by rcql_sb3.experiment.config.resolve_finetune)
        Hyperparameter("finetune", dict, nullable=True, algos=("rcql",), config_only=True),
        # shared by RCQL and BC
        Hyperparameter("learning_rate", float, **_POSITIVE, schedule=True, algos=_BOTH),
        Hyperparameter("batch_size", int, low=1, algos=_BOTH),
        Hyperparameter("policy_kwargs", dict, nullable=True, algos=_BOTH),
        Hyperparameter("dataset_kwargs", dict, nullable=True, algos=_BOTH),
        Hyperparameter("stats_window_size", int, low=1, algos=_BOTH),
        Hyperparameter("tensorboard_log", str, nullable=True, algos=_BOTH),
        Hyperparameter("verbose", int, low=0, algos=_BOTH),
        Hyperparameter("seed", int, low=0, high=2**32 - 1, nullable=True, algos=_BOTH),
        # RCQL (and CQL, which is RCQL with both additions off)
        Hyperparameter("actor_learning_rate", float, **_POSITIVE, schedule=True),
        Hyperparameter("behavior_lr", float, **_POSITIVE, schedule=True),
        Hyperparameter("tau", float, **_FRACTION),
        Hyperparameter("gamma", float, **_FRACTION),
        Hyperparameter(
            "ent_coef",
            float,
            **_POSITIVE,
            choices=("auto",),
            # the initial value must be > 0 (SB3 asserts it): a mantissa with a digit other than 0
            pattern=(r"auto_(?=[0-9.]*[1-9])(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", "'auto_<initial value > 0>'"),
        ),
        Hyperparameter("target_update_interval", int, low=1),
        Hyperparameter("target_entropy", float, choices=("auto",)),
        Hyperparameter("cql_alpha", float, low=0.0),
        Hyperparameter("n_action_samples", int, low=1),
        Hyperparameter("relaxation", bool),
        # > 0: at α_r = 0, 0^0 = 1 would make k ≡ 1 everywhere, CQL under RCQL's name (relaxation=False)
        Hyperparameter("relax_alpha", float, **_POSITIVE),
        # None: log of the uniform density; "auto": C as a quantile of π_β'(a|s) at the dataset's actions
        Hyperparameter("relax_log_c", float, choices=("auto",), nullable=True),
        Hyperparameter("relax_c_quantile", float, low=0.0, high=1.0, low_open=True, high_open=True),
        Hyperparameter("penalty_form", str, choices=PENALTY_FORMS),
        Hyperparameter("optimality_weighting", bool),
        Hyperparameter("weight_temperature", float, **_POSITIVE),
        # >= 1: w averages 1 over a cluster, so a clip below 1 would cut the cluster's average sample too
        # and shrink the whole critic loss rather than bound the outliers
        Hyperparameter("weight_clip", float, low=1.0, nullable=True),
        Hyperparameter("cluster_size", int, low=1),
        Hyperparameter("behavior_refit_freq", int, low=1),
        Hyperparameter("behavior_pretrain_steps", int, low=0),
        Hyperparameter("init_from_behavior", bool),
        Hyperparameter("backup_entropy", bool),
        Hyperparameter("precision", str, choices=PRECISIONS),
        Hyperparameter("compile", bool, choices=COMPILE_MODES),
    )
}


# Arguments of SB3's SAC that have no meaning in offline training (no env steps, the dataset is the buffer):
# where each goes instead, so that a SAC call copied to RCQL fails with that, not a bare TypeError.
SAC_ONLINE_ARGUMENTS = {
    "learning_starts": "finetune",
    "train_freq": "finetune",
    "gradient_steps": "finetune",
    "buffer_size": "finetune",
    "replay_buffer_class": None,
    "replay_buffer_kwargs": None,
    "optimize_memory_usage": None,
    "action_noise": None,
    "use_sde": None,
    "sde_sample_freq": None,
    "use_sde_at_warmup": None,
    "n_steps": None,
}


# Settings of ``finetune`` alone (neither the constructor's nor SAC's): where a constructor or ``load``
# call that gives one should give it instead.
FINETUNE_ONLY_ARGUMENTS = ("offline_fraction",)


def finetune_argument_message(cls: type, name: str, head: str) -> str | None:
    """:return: ``head`` and that ``name`` goes to ``finetune``, or None where it is not one of its own."""
    if name not in FINETUNE_ONLY_ARGUMENTS or not hasattr(cls, "finetune"):
        return None
    return (
        f"{head}: it is a setting of the online fine-tuning; pass it to "
        f"model.finetune(total_timesteps, {name}=...) (it is saved with the model from there on)"
    )


def _keyword_names(cls: type) -> list[str]:
    """:return: the arguments ``cls.__init__`` takes by keyword."""
    return function_keyword_names(cls.__init__)


def function_keyword_names(function: Callable[..., Any]) -> list[str]:
    """:return: the arguments ``function`` takes by keyword (``self`` aside)."""
    return [
        n
        for n, p in inspect.signature(function).parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and n != "self"
    ]


def closest_or_all(name: str, accepted: list[str], listed: list[str] | None = None) -> str:
    """
    :param name: a keyword that is not accepted
    :param accepted: the names that are
    :param listed: the names to list when none is close (default: ``accepted``)
    :return: ``did you mean 'x'?`` for the closest accepted name, else ``it takes a, b, ...``
    """
    close = difflib.get_close_matches(name, accepted, n=1)
    return (
        f"did you mean {close[0]!r}?"
        if close
        else f"it takes {', '.join(accepted if listed is None else listed)}"
    )


def check_method_keywords(owner: str, method: Callable[..., Any], keywords: Mapping[str, Any]) -> None:
    """
    Refuse keyword arguments that ``method`` does not take, with the name a typo meant: Python's own
    error names the mixin that defines the method and suggests nothing.

    :param owner: What the call is called in the message (``"RCQL.finetune"``).
    :param method: The function whose signature decides (unbound).
    :param keywords: The keyword arguments of the call.
    :raises TypeError: for the first keyword ``method`` does not take.
    """
    accepted = function_keyword_names(method)
    for name in keywords:
        if name in accepted:
            continue
        raise TypeError(
            f"{owner}() got an unexpected keyword argument {name!r}: {closest_or_all(name, accepted)}"
        )


def online_argument_message(cls: type, name: str, head: str) -> str:
    """:return: ``head`` and why SAC's online argument ``name`` has no place here, and where it goes."""
    where = SAC_ONLINE_ARGUMENTS[name] if hasattr(cls, "finetune") else None
    why = (
        f"it is an online setting of SB3's SAC, and {cls.__name__} trains from the dataset without env steps"
    )
    if where is not None:
        return f"{head}: {why}; pass it to model.{where}(total_timesteps, {name}=...) instead"
    return f"{head}: {why}, so it has no use here"


def policy_keyword_names(policy_class: type) -> set[str]:
    """
    :return: the keyword arguments ``policy_class`` takes, following ``**kwargs`` up to the base class
        that receives them (RCQLPolicy passes its own to SB3's SACPolicy)
    """
    names: set[str] = set()
    for klass in policy_class.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        parameters = inspect.signature(init).parameters.values()
        names |= {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind == p.VAR_KEYWORD for p in parameters):
            break
    return names - {"self", "observation_space", "action_space", "lr_schedule"}


def check_policy(cls: type, policy: Any) -> type | None:
    """
    Refuse a policy class that is not the algorithm's own (SB3's ``SACPolicy``, say): the algorithm
    needs its policy's observation standardisation by the dataset (and RCQL its behavior networks),
    and would fail later with an ``AttributeError``.

    :param cls: The algorithm class being constructed.
    :param policy: Its ``policy`` argument (an alias such as ``"MlpPolicy"``, or a class).
    :return: the policy class (None: an alias SB3 will refuse itself, or no alias table)
    :raises TypeError: for a class that is not the algorithm's policy or a subclass of it.
    """
    aliases = getattr(cls, "policy_aliases", {})
    own = aliases.get("MlpPolicy")
    policy_class = aliases.get(policy) if isinstance(policy, str) else policy
    if own is None or not isinstance(policy_class, type):
        return None
    if not issubclass(policy_class, own):
        raise TypeError(
            f'{cls.__name__} needs its own policy, {own.__name__} ("MlpPolicy") or a subclass of it, which '
            f"standardises observations by the dataset; got {policy_class.__module__}."
            f'{policy_class.__qualname__}. Pass "MlpPolicy".'
        )
    return policy_class


def check_keywords(cls: type, keywords: Mapping[str, Any]) -> None:
    """
    Refuse keyword arguments that ``cls.__init__`` does not take, saying where they belong.

    Python's own error (``got an unexpected keyword argument``) says neither that a SAC argument is an
    online setting nor which argument a typo meant.

    :param cls: The algorithm class being constructed.
    :param keywords: The keyword arguments of the call.
    :raises TypeError: for the first keyword ``cls.__init__`` does not take.
    """
    accepted = _keyword_names(cls)
    for name in keywords:
        if name in accepted:
            continue
        head = f"{cls.__name__}() got an unexpected keyword argument {name!r}"
        if name in SAC_ONLINE_ARGUMENTS:
            raise TypeError(online_argument_message(cls, name, head))
        finetune_only = finetune_argument_message(cls, name, head)
        if finetune_only is not None:
            raise TypeError(finetune_only)
        hint = closest_or_all(name, accepted, [a for a in accepted if not a.startswith("_")])
        raise TypeError(f"{head}: {hint}")


def check_policy_kwargs(cls: type, policy_kwargs: Any, policy_class: type | None = None) -> None:
    """
    Refuse ``policy_kwargs`` that SB3 would drop without a word: ``use_sde`` (``OffPolicyAlgorithm``
    overwrites it with its own ``use_sde=False``); and names the policy does not take, with the one a
    typo meant (Python's own error would name SB3's ``SACPolicy.__init__`` and suggest nothing).

    :param cls: The algorithm class being constructed.
    :param policy_kwargs: The ``policy_kwargs`` of the call (None: none).
    :param policy_class: The policy they go to (None: the algorithm's ``"MlpPolicy"``).
    :raises ValueError: for ``use_sde=True``.
    :raises TypeError: for a name the policy does not take.
    """
    if not isinstance(policy_kwargs, Mapping):
        return
    if policy_kwargs.get("use_sde"):
        raise ValueError(
            f"{cls.__name__} does not support gSDE (policy_kwargs use_sde=True, which SB3 would ignore "
            "silently): its actor is SAC's plain squashed Gaussian; remove use_sde."
        )
    policy_class = policy_class or getattr(cls, "policy_aliases", {}).get("MlpPolicy")
    if policy_class is None:
        return
    accepted = sorted(policy_keyword_names(policy_class))
    for name in policy_kwargs:
        if name in accepted or name == "use_sde":  # False, as SB3 itself adds it: the algorithm drops it
            continue
        hint = closest_or_all(str(name), accepted)
        raise TypeError(f"policy_kwargs has {name!r}, which {policy_class.__name__} does not take: {hint}")


def check_load_keywords(cls: type, keywords: Mapping[str, Any]) -> None:
    """
    Refuse a keyword of ``cls.load`` that is a near miss of a constructor argument (``datset``), or one
    of SAC's online settings or of ``finetune``'s own (``buffer_size``, ``offline_fraction``: they belong
    to ``finetune``): SB3's ``load`` sets any name as an attribute, so either would pass silently, and a
    misspelt dataset be missing at ``learn``.
    Other names pass through, as in SB3.

    :param cls: The algorithm class loading.
    :param keywords: The keyword arguments of ``load``.
    :raises TypeError: for the first near miss.
    """
    accepted = _keyword_names(cls)
    for name in keywords:
        if name in SAC_ONLINE_ARGUMENTS and name not in accepted:
            # SB3's load would set it as an attribute that nothing reads
            raise TypeError(
                online_argument_message(cls, name, f"{cls.__name__}.load() got the keyword argument {name!r}")
            )
        finetune_only = finetune_argument_message(
            cls, name, f"{cls.__name__}.load() got the keyword argument {name!r}"
        )
        if finetune_only is not None:  # SB3's load would set it unchecked, for finetune to fail on later
            raise TypeError(finetune_only)
        close = [] if name in accepted else difflib.get_close_matches(name, accepted, n=1, cutoff=0.8)
        if close:
            raise TypeError(
                f"{cls.__name__}.load() got the keyword argument {name!r}, which is no argument of "
                f"{cls.__name__}: did you mean {close[0]!r}?"
            )


def hyperparameters(algo: str, config: bool = False) -> dict[str, Hyperparameter]:
    """
    :param algo: ``"rcql"``, ``"cql"`` or ``"bc"`` (or the class name ``"RCQL"``, ``"BC"``).
    :param config: Include the keys of a config entry that are not constructor arguments.
    :return: name -> row of the table, for that algorithm.
    """
    key = algo.lower()
    key = "rcql" if key == "cql" else key
    if key not in _BOTH:
        raise ValueError(f"unknown algorithm {algo!r}: use one of rcql, cql, bc")
    return {n: p for n, p in HYPERPARAMETERS.items() if key in p.algos and (config or not p.config_only)}


def check_hyperparams(
    algo: str,
    values: Mapping[str, Any],
    config: bool = False,
    coerce: bool = False,
    on_unknown: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """
    Check hyperparameters against the table before anything is built.

    :param algo: ``"rcql"``, ``"cql"`` or ``"bc"``.
    :param values: name -> value; names the table does not hold for ``algo`` (``self``, ``env``,
        ``device``, ...) are passed through unchecked, so a constructor can pass its ``locals()``.
    :param config: ``values`` is a config entry: its non-constructor keys (``n_timesteps``, ``policy``)
        are checked too.
    :param coerce: Turn whole floats into ints where an int belongs (``behavior_pretrain_steps:1e4``).
    :param on_unknown: Called with each name the table does not hold (e.g. to reject it).
    :return: the values, coerced where asked.
    :raises HyperparameterError: for the first value that is not allowed.
    :raises ImportError: for a ``tensorboard_log`` without tensorboard installed (not with ``config``).
    """
    table = hyperparameters(algo, config=config)
    if isinstance(values.get("device"), str):
        check_device(values["device"])
    checked = dict(values)
    for name, value in values.items():
        if name in table:
            checked[name] = table[name].check(value, coerce=coerce)
        elif on_unknown is not None:
            on_unknown(name)
    # after its type check: a constructor's (or load's) value, not a config's (-tb sets it there)
    if not config and checked.get("tensorboard_log") is not None:
        check_tensorboard_installed(checked["tensorboard_log"])
    return checked


def tensorboard_installed() -> bool:
    """:return: whether SB3 can write TensorBoard event files here (the ``tensorboard`` package)."""
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def check_tensorboard_installed(tensorboard_log: Any) -> None:
    """
    Refuse ``tensorboard_log`` without tensorboard before the dataset is loaded and clustered: SB3
    would raise only when ``learn`` sets up its logger.

    :param tensorboard_log: the constructor's (or ``load``'s) ``tensorboard_log``, not None
    :raises ImportError: where tensorboard is not installed (the class SB3 raises)
    """
    if not tensorboard_installed():
        raise ImportError(
            f"tensorboard_log={os.fspath(tensorboard_log)!r} needs tensorboard, which is not installed: "
            "pip install tensorboard, or leave tensorboard_log=None."
        )


def check_device(device: str) -> None:
    """
    Refuse a device name torch does not know, as the constructor's first check (torch would fail in
    SB3's setup with its list of backends). A CUDA device without CUDA falls back to the CPU, as SB3's.

    :param device: ``"auto"`` or a torch device name
    :raises HyperparameterError: for a name that is not a torch device
    """
    if device == "auto":
        return
    import torch as th

    try:
        th.device(device)
    except (RuntimeError, TypeError) as e:
        raise HyperparameterError(
            f"device={device!r} is not a torch device: use 'auto', 'cpu', 'cuda' or 'cuda:<index>'"
        ) from e


def env_spec(env: Any) -> Any:
    """:return: the ``EnvSpec`` of a gymnasium env or of a VecEnv's first env (``DummyVecEnv``), or None."""
    spec = getattr(env, "spec", None)
    if spec is None and getattr(env, "envs", None):
        spec = getattr(env.envs[0], "spec", None)
    return spec


def check_env(env: Any, algo: str, verbose: int = 0, needed: bool = True, env_id: str | None = None) -> Any:
    """
    Fail early, in one sentence, for an env the algorithm cannot use (SB3 would assert later, or fail
    on a missing attribute), and warn about one it would use wrongly.

    :param env: A gymnasium env, an SB3 VecEnv, or an env id. An id is made here with SB3's
        ``maybe_make_env``, as SB3's constructor would make it, so that its action space is checked too.
    :param algo: The algorithm's name for the messages (``"RCQL"``).
    :param verbose: Passed to ``maybe_make_env``.
    :param needed: The model is built now and takes its spaces from the env (False: ``load`` builds
        the model from a zip, which holds the spaces, so the env may be None).
    :param env_id: The dataset's env, named in the message when ``env`` is None but needed.
    :return: the env (made, when ``env`` is an id)
    :raises UnsupportedSpaceError: when the action space is not a ``gymnasium.spaces.Box``, or the
        observation space not a 1-D one.
    :raises ValueError: when ``env`` is None but ``needed``.
    """
    import warnings

    from gymnasium import spaces
    from stable_baselines3.common.base_class import maybe_make_env
    from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

    if env is None:
        if needed:
            make = (
                f"gym.make({env_id!r}), or {env_id!r}"
                if env_id
                else "gym.make(<the dataset's env id>), or the env id"
            )
            raise ValueError(
                f"{algo} needs an env for its observation and action spaces (offline it is never stepped): "
                f"pass env={make} itself."
            )
        return env
    env = maybe_make_env(env, verbose)
    spec = env_spec(env)
    name = spec.id if spec is not None else type(env).__name__
    space = getattr(env, "action_space", None)
    if space is not None and not isinstance(space, spaces.Box):
        raise UnsupportedSpaceError(f"{algo} needs a continuous (Box) action space; {name} has {space}")
    # before SB3's own check, which would ask for a MultiInputPolicy that the algorithm does not have
    obs_space = getattr(env, "observation_space", None)
    if obs_space is not None and not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
        raise UnsupportedSpaceError(
            f"{algo} needs flat (1-D Box) observations; {name} has {obs_space}. Wrap the env in "
            "gymnasium.wrappers.FlattenObservation, with a dataset whose observations are flat too."
        )
    normalize = unwrap_vec_normalize(env) if isinstance(env, VecEnv) else None
    if normalize is not None and normalize.norm_obs:
        warnings.warn(
            f"{algo}'s policy standardises observations with the dataset's statistics, and this env is "
            "wrapped in VecNormalize(norm_obs=True): observations it gives the model are scaled twice. "
            "Pass the env without VecNormalize (raw observations, as in the dataset).",
            UserWarning,
            stacklevel=user_stacklevel(),
        )
    return env
