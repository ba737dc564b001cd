"""A run's configuration: rl-zoo-style ``zoo_configs/<algo>.yml`` entries, ``-params`` overrides, the
hyperparameter checks (rcql_sb3/params.py) and the fine-tuning block, resolved into a :class:`RunSpec`
before anything is built or written."""

from __future__ import annotations

import ast
import difflib
import importlib.resources
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from rcql_sb3.experiment.algos import ALGOS
from rcql_sb3.experiment.errors import UserError, yaml_error
from rcql_sb3.params import SAC_ONLINE_ARGUMENTS, HyperparameterError, check_hyperparams, hyperparameters

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

# Keys of a config entry that are not constructor arguments of the algorithm.
NON_ALGO_KEYS = ("n_timesteps", "policy", "dataset", "env", "finetune")
# What a run's flags set, not its config entry: -params or an entry that sets one of them would either be
# ignored (the dataset, the env) or clash with the flag's value (seed: "got multiple values").
FLAG_KEYS = {
    "dataset": "--dataset",
    "env": "--env",
    "seed": "--seed",
    "tensorboard_log": "-tb/--tensorboard-log",
    "verbose": "--verbose",
}


def task_name(dataset_id: str) -> str:
    """
    :return: the folder name of a dataset id: ``bench/hopper/medium-v0`` -> ``bench-hopper-medium-v0``; a
        dataset folder's path gives its last parts without the leading ``/`` or ``.`` (a name that starts
        with ``-`` reads as an option in a shell): ``/data/minari/mine/x-v0/`` -> ``data-minari-mine-x-v0``
    """
    return dataset_id.strip("/").replace("/", "-").lstrip(".-") or "dataset"


def parse_value(text: str) -> Any:
    """
    A ``-params`` value, as rl-zoo reads them: a Python literal (``1e-4``, ``True``, ``[256, 256]``,
    ``None``), else the plain string (``dict(...)`` / ``nn.ReLU`` expressions for ``policy_kwargs``
    are evaluated later, by :func:`eval_policy_kwargs`).

    :param text: the text after ``key:``
    :return: the value
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_params(items: Sequence[str] | None) -> dict[str, Any]:
    """
    :param items: ``key:value`` strings (rl-zoo's ``-params``)
    :return: the overrides
    """
    params: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise UserError(f"-params takes key:value pairs (e.g. cql_alpha:10), got '{item}'")
        params[key] = parse_value(value)
    return params


class _PolicyKwargsNames(dict):
    """The names a ``policy_kwargs`` string may use. ``th`` and ``nn`` import torch when first looked
    up: the common ``"dict(net_arch=[256, 256])"`` needs neither, so a bad hyperparameter beside it is
    reported without waiting seconds for torch."""

    def __init__(self) -> None:
        super().__init__(dict=dict)

    def __missing__(self, name: str) -> Any:
        if name not in ("th", "nn"):
            raise NameError(f"name {name!r} is not defined (the names are dict, th and nn)")
        import torch

        self.update(th=torch, nn=torch.nn)
        return self[name]


def eval_policy_kwargs(value: Any) -> dict[str, Any]:
    """
    ``policy_kwargs`` from a config: a mapping, or rl-zoo's string form ``"dict(net_arch=[256, 256])"``
    (evaluated with only ``dict``, ``th`` (torch) and ``nn`` (``torch.nn``) in scope, the names rl-zoo's
    configs use: ``activation_fn=nn.ReLU``, ``optimizer_class=th.optim.AdamW``).

    :param value: dict, string or None
    :return: the keyword arguments
    """
    if value is None:
        return {}
    if isinstance(value, dict):
        return dict(value)
    try:
        result = eval(str(value), {"__builtins__": {}}, _PolicyKwargsNames())  # noqa: S307
    except Exception as e:
        raise UserError(f"cannot read policy_kwargs {value!r}: {e}") from e
    if not isinstance(result, dict):
        raise UserError(f"policy_kwargs must be a dict, got {value!r}")
    return result


#: policy_kwargs the algorithms set themselves (SB3's use_sde; RCQL's behavior-network switches, which
#: come from top-level hyperparameters): not the user's, so not written back into a config
ALGORITHM_POLICY_KWARGS = frozenset({"use_sde", "behavior_lr", "use_behavior"})


def policy_kwargs_text(model: Any) -> str:
    """
    A built model's ``policy_kwargs`` in rl-zoo's string form, with the network it really has: a
    model continued with ``-i`` keeps its saved network, whatever the config says, and its saved
    ``policy_kwargs`` lack ``net_arch`` where it was the default. :func:`eval_policy_kwargs` reads the
    text back (``torch.nn`` classes are written ``nn.Name``, ``torch.optim`` ones ``th.optim.Name``;
    other classes by their ``repr``, which a config cannot read: its namespace is ``dict``, ``th`` and
    ``nn``, as rl-zoo's).

    :param model: an algorithm with its policy built
    :return: e.g. ``"dict(net_arch=[64, 64])"``
    """
    import inspect

    import torch as th
    from torch import nn

    def text(value: Any) -> str:
        if inspect.isclass(value) and getattr(nn, value.__name__, None) is value:
            return f"nn.{value.__name__}"
        if inspect.isclass(value) and getattr(th.optim, value.__name__, None) is value:
            return f"th.optim.{value.__name__}"
        if isinstance(value, dict):
            return "{" + ", ".join(f"{k!r}: {text(v)}" for k, v in value.items()) + "}"
        if isinstance(value, (list, tuple)):
            items = ", ".join(text(v) for v in value)
            return f"[{items}]" if isinstance(value, list) else f"({items}{',' if len(value) == 1 else ''})"
        return repr(value)

    kwargs = {k: v for k, v in (model.policy_kwargs or {}).items() if k not in ALGORITHM_POLICY_KWARGS}
    kwargs["net_arch"] = model.policy.net_arch
    return "dict(" + ", ".join(f"{k}={text(v)}" for k, v in sorted(kwargs.items())) + ")"


def config_dir() -> Traversable:
    """
    :return: the folder of the shipped ``<algo>.yml`` files, the package data ``rcql_sb3.zoo_configs``: in
        a checkout a symlink to the repository's top-level ``zoo_configs/``, in a wheel the files
        themselves. Where a checkout has no symlinks (git on Windows without them), that folder itself.
    """
    try:
        return importlib.resources.files("rcql_sb3.zoo_configs")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "zoo_configs"


def default_conf_file(algo: str) -> Traversable:
    """:return: the shipped ``zoo_configs/<algo>.yml`` (see :func:`config_dir`)."""
    return config_dir() / f"{algo}.yml"


def resolve_hyperparams(
    algo: str,
    dataset_id: str,
    env_id: str | None = None,
    conf_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """
    The hyperparameters of one run: the config entry of the task (dataset id, else env id, else
    ``default``), then ``overrides`` on top.

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset_id: the dataset's Minari id
    :param env_id: the env id (second lookup key)
    :param conf_file: YAML file (default: ``zoo_configs/<algo>.yml``)
    :param overrides: ``-params`` values
    :return: (the config key used, hyperparameters including ``n_timesteps`` and ``policy``)
    """
    path = Path(conf_file) if conf_file is not None else default_conf_file(algo)
    if not path.is_file():
        raise UserError(f"config file {path} not found: pass -conf/--conf-file PATH.yml")
    try:
        config = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read {path}: {e}") from e
    except yaml.YAMLError as e:
        raise yaml_error(path, e) from e
    if not isinstance(config, dict):
        raise UserError(f"{path} must map task names to hyperparameters, got a {type(config).__name__}")
    for key in (dataset_id, env_id, "default"):
        if key is not None and key in config:
            break
    else:
        raise UserError(
            f"no hyperparameters for '{dataset_id}'{f' or {env_id}' if env_id else ''} in {path}: "
            "add an entry for it (or a 'default' entry), or pass -conf with another file"
        )
    if not isinstance(config[key] or {}, dict):
        raise UserError(f"entry '{key}' of {path} must map hyperparameter names to values")
    hyperparams = dict(config[key] or {})
    hyperparams.update(overrides or {})
    return key, hyperparams


# rl-zoo's keys for the env it trains in, which offline training has no use for: why, for the error
# (difflib would offer a look-alike, "n_envs" -> "env")
RL_ZOO_ONLY = {
    "n_envs": "offline training steps no envs (it samples the dataset); rl-zoo's n_envs has no use here",
    "normalize": "the policy standardises observations by the dataset's statistics itself, so "
    "VecNormalize would scale them twice: remove it",
    "env_wrapper": "the training env is only for spaces and evaluation, and a wrapper that changes "
    "observations would no longer match the dataset: remove it",
    "frame_stack": "the dataset's observations are single frames, so stacked ones would not match "
    "it: remove it",
    "callback": "pass callbacks to learn(callback=...) in Python; rcql-train adds its own evaluation "
    "and checkpoints (--eval-freq, --save-freq)",
}


def check_config(algo: str, params: dict[str, Any]) -> dict[str, Any]:
    """
    Check a resolved config entry against the hyperparameter table (rcql_sb3/params.py) before
    anything is built or written.

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param params: the entry with ``-params`` applied (``policy_kwargs`` may still be a string)
    :return: the entry with ``policy_kwargs`` evaluated and whole floats made ints where ints belong
    :raises HyperparameterError: for an unknown name or a value that is not allowed
    """
    known = hyperparameters(algo, config=True)

    def unknown(name: str) -> None:
        head = f"unknown hyperparameter '{name}' for {algo}"
        if name in RL_ZOO_ONLY:
            raise HyperparameterError(f"{head}: {RL_ZOO_ONLY[name]}")
        if SAC_ONLINE_ARGUMENTS.get(name) == "finetune" and algo != "bc":
            raise HyperparameterError(
                f"{head}: it is an online setting of SB3's SAC, and offline training takes no env steps; "
                "set it in the entry's finetune: block, used with --finetune-steps N"
            )
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean '{close[0]}'? (" if close else ""
        raise HyperparameterError(
            f"{head}: {hint}use one of {', '.join(sorted(known))}{')' if close else ''}"
        )

    params = dict(params)
    if "policy_kwargs" in params:
        params["policy_kwargs"] = eval_policy_kwargs(params["policy_kwargs"])
    for name in schedule_keys(algo):
        if name in params:
            params[name] = parse_schedule(name, params[name])
    return check_hyperparams(algo, params, config=True, coerce=True, on_unknown=unknown)


def schedule_keys(algo: str) -> list[str]:
    """:return: the hyperparameters of ``algo`` that may be schedules (``learning_rate``, ...)."""
    return [name for name, row in hyperparameters(algo, config=True).items() if row.schedule]


def parse_schedule(name: str, value: Any) -> Any:
    """
    rl-zoo's schedule strings: ``"lin_<initial value>"`` is a rate that falls linearly from the
    initial value to 0 over the run (SB3's ``LinearSchedule``); any other value is returned as it is.

    :param name: the hyperparameter (for the error message)
    :param value: its value in the config
    :raises HyperparameterError: for a ``lin_`` string whose initial value is not a number
    """
    if not (isinstance(value, str) and value.startswith("lin_")):
        return value
    try:
        initial = float(value[len("lin_") :])
    except ValueError:
        raise HyperparameterError(
            f"hyperparameter {name}={value!r} is invalid: "
            "a schedule is 'lin_<initial value>', e.g. 'lin_3e-4'"
        ) from None
    from stable_baselines3.common.utils import LinearSchedule  # SB3 imports torch: not for --help

    return LinearSchedule(initial, 0.0, 1.0)


def resolve_finetune(algo: str, params: dict[str, Any], steps: int | None) -> tuple[int, dict[str, Any]]:
    """
    The fine-tuning of a run: its env steps and the arguments of ``RCQL.finetune`` (the config's
    ``finetune:`` block, whose ``n_timesteps`` applies when ``steps`` is None or < 0).

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param params: the run's hyperparameters
    :param steps: ``--finetune-steps``
    :return: (env steps, 0 for none; keyword arguments of ``finetune``)
    """
    block = params.get("finetune") or {}
    if not isinstance(block, dict):
        raise UserError(
            f"the config's finetune: entry must be a mapping of finetune() arguments, got {block!r}"
        )
    kwargs = {k: v for k, v in block.items() if k != "n_timesteps"}
    steps = int(steps if steps is not None and steps >= 0 else block.get("n_timesteps", 0))
    if steps > 0 and algo == "bc":
        raise UserError(
            "BC has no critic to fine-tune online: use --algo rcql or --algo cql with --finetune-steps"
        )
    if steps > 0:
        from rcql_sb3.finetune import FinetuneMixin
        from rcql_sb3.params import check_method_keywords

        # YAML's 1e3 is a float (!!float 1e3 is how rl-zoo writes 1e6): whole ones count where ints belong
        for name in ("learning_starts", "gradient_steps", "buffer_size"):
            value = kwargs.get(name)
            if isinstance(value, float) and value.is_integer():
                kwargs[name] = int(value)
        try:  # before the offline training, so a bad block costs nothing
            check_method_keywords("finetune", FinetuneMixin.check_finetune_settings, kwargs)
            FinetuneMixin.check_finetune_settings(**kwargs)
        except (TypeError, ValueError) as e:
            raise UserError(f"bad setting in the finetune block: {e}") from e
    return steps, kwargs


@dataclass
class RunSpec:
    """
    One run, resolved and checked: what ``config.yml`` saves and what the algorithm is built with.

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset: the dataset's Minari id
    :param env_id: the evaluation env's id
    :param seed: random seed (None: random)
    :param config_key: the config entry used (the dataset id, the env id or ``default``)
    :param hyperparams: the entry with the overrides, as saved (``policy_kwargs`` as written)
    :param algo_kwargs: the constructor's keyword arguments (``--algo``'s fixed ones under the entry)
    :param n_timesteps: gradient steps
    :param finetune_steps: env steps of online fine-tuning afterwards (0: none)
    :param finetune_kwargs: further arguments of ``finetune`` (the entry's ``finetune:`` block)
    """

    algo: str
    dataset: str
    env_id: str | None
    seed: int | None
    config_key: str
    hyperparams: dict[str, Any]
    algo_kwargs: dict[str, Any]
    n_timesteps: int
    finetune_steps: int = 0
    finetune_kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def task(self) -> str:
        """The run folder's name stem (:func:`task_name` of the dataset)."""
        return task_name(self.dataset)

    @property
    def class_name(self) -> str:
        """``rcql`` or ``bc``: the class that runs ``algo``."""
        return ALGOS[self.algo][0]

    @property
    def policy(self) -> str:
        return self.hyperparams.get("policy", "MlpPolicy")

    def saved_config(self) -> dict[str, Any]:
        """:return: the content of ``<run>/<task>/config.yml``."""
        head = {"algo": self.algo, "dataset": self.dataset, "env": self.env_id, "seed": self.seed}
        return {**head, "config_key": self.config_key, **self.hyperparams}


def resolve_run(
    algo: str,
    dataset: str,
    env_id: str | None = None,
    seed: int | None = 0,
    conf_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    n_timesteps: int | None = None,
    finetune_steps: int | None = None,
) -> RunSpec:
    """
    Resolve and check one run's configuration (nothing is built or written).

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset: the dataset's Minari id
    :param env_id: the evaluation env's id (the config's second lookup key)
    :param seed: random seed
    :param conf_file: hyperparameter YAML (default: ``zoo_configs/<algo>.yml``)
    :param overrides: ``-params`` values
    :param n_timesteps: gradient steps (None or <= 0: the entry's ``n_timesteps``)
    :param finetune_steps: ``--finetune-steps`` (None or < 0: the entry's ``finetune: n_timesteps``)
    :return: the run
    """
    if flagged := sorted(FLAG_KEYS.keys() & (overrides or {}).keys()):
        flag = FLAG_KEYS[flagged[0]]
        raise UserError(f"-params {flagged[0]}:... is what {flag} sets: pass {flag} instead")
    config_key, params = resolve_hyperparams(algo, dataset, env_id, conf_file, overrides)
    for name in sorted(FLAG_KEYS.keys() & params.keys()):
        if name in ("dataset", "env") and params[name] in (None, dataset, env_id):
            params.pop(name)  # the run's own (an exported entry may name its task): nothing to refuse
            continue
        where = conf_file if conf_file is not None else f"zoo_configs/{algo}.yml"
        raise UserError(
            f"entry '{config_key}' of {where} sets {name}: {params[name]!r}, which the run's "
            f"{FLAG_KEYS[name]} sets: remove it from the entry, or pass {FLAG_KEYS[name]}"
        )
    if n_timesteps is not None and n_timesteps > 0:
        params["n_timesteps"] = n_timesteps
    steps, finetune_kwargs = resolve_finetune(algo, params, finetune_steps)
    if steps == 0:
        params.pop("finetune", None)  # recorded only for runs that fine-tune
    checked = check_config(algo, params)
    # the saved config.yml keeps policy_kwargs and schedules as written (rl-zoo's string forms are valid
    # YAML, nn.ReLU and a LinearSchedule are not)
    as_written = ("policy_kwargs", *schedule_keys(algo))
    params = {**checked, **{k: params[k] for k in as_written if k in params}}
    if params.get("n_timesteps") is None:
        raise UserError("give the number of gradient steps: -n/--n-timesteps N, or n_timesteps in the config")
    return RunSpec(
        algo=algo,
        dataset=dataset,
        env_id=env_id,
        seed=seed,
        config_key=config_key,
        hyperparams=params,
        algo_kwargs={**ALGOS[algo][1], **{k: v for k, v in checked.items() if k not in NON_ALGO_KEYS}},
        n_timesteps=int(params["n_timesteps"]),
        finetune_steps=steps,
        finetune_kwargs=finetune_kwargs,
    )
