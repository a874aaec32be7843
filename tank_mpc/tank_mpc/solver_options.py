"""The options each solver is built with: CasADi's nlpsol plugins of the NMPC (sqpmethod with
qrqp, fatrop, ipopt) and OSQP (LMPC, LTV MPC); the defaults come from the settings, and the
pass-through ``nmpc.solver_options`` / ``lmpc.solver_options`` (a YAML mapping in a string
parameter, as ROS parameters cannot be mappings) goes over them, checked against the names
each solver accepts. An unknown option, one that a setting owns, or a value the solver
refuses is a ValueError naming the parameter (docs/nmpc.md, "Solver options")."""
from __future__ import annotations

import difflib
import functools
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp
import yaml

if TYPE_CHECKING:
    from tank_mpc.settings import MPCSettings

#: The CasADi nlpsol plugin of each NMPC solver.
PLUGINS = {"sqp": "sqpmethod", "fatrop": "fatrop", "ipopt": "ipopt"}
#: The QP solver of the SQP (its code is generated with the SQP's).
QP_SOLVER = "qrqp"
#: Iteration limit of each QP of the SQP (qrqp cycles on some degenerate QPs; the
#: SQP recovers from a QP cut off after this many iterations).
QP_MAX_ITERATIONS = 50
#: OSQP's step size rho at setup and after reset() (OSQP's default).
OSQP_RHO = 0.1
#: OSQP adapts rho every this many iterations (25 left an LTV problem unsolved after 20 000): a fixed count, where OSQP's default (0)
#: adapts after a fraction of its measured setup time, which makes the iterations, and so
#: the solution returned at the iteration limit, depend on the machine's load.
OSQP_ADAPTIVE_RHO_INTERVAL = 50
#: The ROS parameters of the pass-through.
NMPC_PARAMETER, LMPC_PARAMETER = "nmpc.solver_options", "lmpc.solver_options"
#: Options that the settings or the NLP's structure own, per NMPC solver: what to set instead.
NMPC_OWNED = {
    "sqp": {"max_iter": "nmpc.max_iterations", "tol_pr": "nmpc.tolerance", "tol_du": "nmpc.tolerance",
            "qpsol": f"nothing (the SQP's QP solver is {QP_SOLVER})",
            "error_on_fail": "nothing (a failed solve goes to the fallback)"},
    "fatrop": {**{name: "nothing (the structure of the NLP)" for name in ("structure_detection", "N", "nx", "nu", "ng")},
               "fatrop.tol": "nmpc.tolerance", "fatrop.max_iter": "nmpc.max_iterations",
               "error_on_fail": "nothing (a failed solve goes to the fallback)"},
    "ipopt": {"ipopt.tol": "nmpc.tolerance", "ipopt.max_iter": "nmpc.max_iterations",
              "ipopt.max_wall_time": "nmpc.time_budget",
              "error_on_fail": "nothing (a failed solve goes to the fallback)"},
}
#: Plugins whose own options are a nested mapping (or dotted names ``plugin.option``).
NESTED = {"fatrop": "fatrop", "ipopt": "ipopt"}
#: OSQP settings that the settings own.
OSQP_OWNED = {"eps_abs": "lmpc.tolerance", "eps_rel": "lmpc.tolerance", "max_iter": "lmpc.max_iterations"}
#: OSQP settings of its Python interface beyond the fields of OSQPSettings.
OSQP_EXTRA = ("solver_type", "cg_preconditioner")


def parse_solver_options(text: str, parameter: str) -> dict[str, Any]:
    """The mapping of option names to values in ``text`` (YAML or JSON; empty: none)."""
    try:
        options = yaml.safe_load(text) if text.strip() else {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{parameter} must be a YAML mapping such as \"{{max_iter_ls: 5}}\": {exc}") from None
    if options is None:
        return {}
    if not isinstance(options, Mapping) or not all(isinstance(key, str) for key in options):
        raise ValueError(f"{parameter} must be a YAML mapping of option names to values, got {text!r}")
    return dict(options)


def _unknown(parameter: str, name: str, solver: str, known: list[str]) -> ValueError:
    close = difflib.get_close_matches(name, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return ValueError(f"{parameter}: {solver} has no option {name!r}{hint}")


def _casadi_reason(exc: RuntimeError) -> str:
    """CasADi's reason without its source locations."""
    lines = [re.sub(r"^\.\.\./\S+:\d+: ", "", line).strip() for line in str(exc).splitlines()]
    lines = [line for line in lines if line and not line.startswith(("Error in Function", "Error calling", "Assertion"))]
    return lines[0] if lines else str(exc)


@functools.lru_cache(maxsize=None)
def _probe_nlp() -> dict[str, ca.SX]:
    x = ca.SX.sym("x")
    return {"x": x, "f": (x - 1.0) ** 2, "g": x}


@functools.lru_cache(maxsize=None)
def _reference_function(plugin: str) -> ca.Function:
    """An nlpsol of ``plugin`` on a one-variable NLP (or, for ``qrqp``, a conic): whose
    has_option() says which names the plugin accepts."""
    if plugin == QP_SOLVER:
        return ca.conic("probe", QP_SOLVER, {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)},
                        sqp_options(None, 1)["qpsol_options"])
    return ca.nlpsol("probe", plugin, _probe_nlp(), base_options(plugin))


def base_options(plugin: str) -> dict[str, Any]:
    """The options of ``plugin`` that keep it silent."""
    if plugin == "ipopt":
        return {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
    if plugin == "fatrop":
        return {"print_time": False, "fatrop": {"print_level": 0}}
    return {key: value for key, value in sqp_options(None, 1).items()
            if key in ("qpsol", "qpsol_options") or key.startswith("print_")}


def check_nmpc_options(solver: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` for NMPC solver ``solver`` checked (names against the plugin's, owned ones
    refused, then a one-variable NLP built and solved with them): the options with a nested
    mapping of the plugin's own options written as dotted names ``plugin.option``."""
    parameter, plugin = NMPC_PARAMETER, PLUGINS[solver]
    flat: dict[str, Any] = {}
    for name, value in options.items():
        if name == NESTED.get(plugin) and isinstance(value, Mapping):
            flat.update({f"{name}.{key}": item for key, item in value.items()})
        else:
            flat[name] = value
    reference = _reference_function(plugin)
    for name, value in flat.items():
        if name in NMPC_OWNED[solver]:
            raise ValueError(f"{parameter}: {name!r} is not a pass-through option of {plugin}: set "
                             f"{NMPC_OWNED[solver][name]} instead")
        head = name.split(".")[0] if plugin in NESTED else name
        if not reference.has_option(head):
            raise _unknown(parameter, name, f"CasADi's {plugin} (nmpc.solver {solver})", ca.nlpsol_options(plugin))
        if name == "qpsol_options":
            if not isinstance(value, Mapping):
                raise ValueError(f"{parameter}: qpsol_options must be a mapping, got {value!r}")
            for key in value:
                if not _reference_function(QP_SOLVER).has_option(key):
                    raise _unknown(parameter, f"qpsol_options.{key}", f"CasADi's {QP_SOLVER}",
                                   ca.conic_options(QP_SOLVER))
    try:
        probe = ca.nlpsol("probe", plugin, _probe_nlp(), merge(base_options(plugin), _nested(plugin, flat)))
        probe(x0=0.0, lbg=-1.0, ubg=2.0)
    except RuntimeError as exc:
        raise ValueError(f"{parameter}: CasADi's {plugin} refused them: {_casadi_reason(exc)}") from None
    return flat


def _nested(plugin: str, flat: Mapping[str, Any]) -> dict[str, Any]:
    """fatrop takes its own options as a mapping only: ``fatrop.x`` -> {"fatrop": {"x": ...}}."""
    if plugin != "fatrop":
        return dict(flat)
    out: dict[str, Any] = {key: value for key, value in flat.items() if not key.startswith("fatrop.")}
    own = {key.split(".", 1)[1]: value for key, value in flat.items() if key.startswith("fatrop.")}
    return merge(out, {"fatrop": own}) if own else out


def merge(defaults: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``defaults`` with ``overrides`` over them; mappings are merged one level deep."""
    out = dict(defaults)
    for key, value in overrides.items():
        out[key] = {**out[key], **value} if isinstance(out.get(key), Mapping) and isinstance(value, Mapping) else value
    return out


def sqp_options(settings: MPCSettings | None, max_iter: int) -> dict[str, Any]:
    """CasADi's sqpmethod with qrqp, silent (``settings`` None: the tolerances left out)."""
    options = {
        "qpsol": QP_SOLVER,
        "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                          "error_on_fail": False, "min_lam": 1e-12, "max_iter": QP_MAX_ITERATIONS},
        "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
        "max_iter": max_iter, "min_step_size": 1e-14, "error_on_fail": False, "calc_lam_p": False,
    }
    if settings is not None:
        options.update(tol_pr=settings.nmpc_tol, tol_du=settings.nmpc_tol)
    return options


def nmpc_solver_options(solver: str, settings: MPCSettings, max_iter: int, budget: float,
                        pass_through: bool = True) -> dict[str, Any]:
    """The options of NMPC solver ``solver``: the defaults, then (``pass_through``) those of
    ``nmpc.solver_options``, checked (:func:`check_nmpc_options`)."""
    if solver == "ipopt":
        options = {
            **base_options("ipopt"),
            "ipopt.tol": settings.nmpc_tol, "ipopt.max_iter": max_iter, "ipopt.max_wall_time": min(budget, 1e20),
            "ipopt.bound_relax_factor": 0.0, "ipopt.mu_strategy": "adaptive", "error_on_fail": False,
        }
    elif solver == "fatrop":
        N = settings.N
        options = {
            "structure_detection": "manual", "N": N, "nx": [0] + [2] * N, "nu": [2] * N + [0],
            "ng": [3] * N + [0], "print_time": False, "error_on_fail": False,
            # A small initial barrier and bound push keep the iterates near the warm
            # start: 4-7 iterations a sample instead of 12-20.
            "fatrop": {"print_level": 0, "tol": settings.nmpc_tol, "max_iter": max_iter,
                       "mu_init": 1e-6, "bound_push": 1e-8, "bound_frac": 1e-8},
        }
    else:
        options = sqp_options(settings, max_iter)
    user = nmpc_pass_through(settings, solver) if pass_through else {}
    return merge(options, _nested(PLUGINS[solver], user)) if user else options


def nmpc_pass_through(settings: MPCSettings, solver: str) -> dict[str, Any]:
    """The options of ``nmpc.solver_options`` for NMPC solver ``solver``, checked
    (:func:`check_nmpc_options`); ValueError naming the parameter."""
    user = parse_solver_options(settings.nmpc_solver_options, NMPC_PARAMETER)
    return check_nmpc_options(solver, user) if user else {}


@functools.lru_cache(maxsize=None)
def osqp_setting_names() -> tuple[str, ...]:
    """The settings OSQP's Python interface accepts: the fields of its OSQPSettings and
    :data:`OSQP_EXTRA`."""
    fields = osqp.OSQP().ext.OSQPSettings.__dict__
    return tuple(sorted([name for name in fields if not name.startswith("_")] + list(OSQP_EXTRA)))


def check_osqp_options(options: Mapping[str, Any]) -> None:
    """``options`` checked: names against :func:`osqp_setting_names`, owned ones refused, then
    a one-variable QP set up with them."""
    if not options:
        return
    for name in options:
        if name in OSQP_OWNED:
            raise ValueError(f"{LMPC_PARAMETER}: {name!r} is not a pass-through option of OSQP: set "
                             f"{OSQP_OWNED[name]} instead")
        if name not in osqp_setting_names():
            raise _unknown(LMPC_PARAMETER, name, "OSQP", list(osqp_setting_names()))
        fields = osqp.OSQP().ext.OSQPSettings()
        if name not in OSQP_EXTRA:
            try:
                setattr(fields, name, options[name])
            except TypeError:
                raise ValueError(f"{LMPC_PARAMETER}: OSQP's {name} takes a {type(getattr(fields, name)).__name__}, "
                                 f"got {options[name]!r}") from None
    one = sp.csc_matrix(np.ones((1, 1)))
    try:
        osqp.OSQP().setup(one, np.zeros(1), one, -np.ones(1), np.ones(1), **{"verbose": False, **options})
    except (ValueError, TypeError, AssertionError, osqp.OSQPException) as exc:
        reason = f"its setup failed (OSQP error {exc})" if isinstance(exc, osqp.OSQPException) else exc
        raise ValueError(f"{LMPC_PARAMETER}: OSQP refused them: {reason}") from None


def osqp_options(settings: MPCSettings) -> dict[str, Any]:
    """The OSQP settings of the LMPC and the LTV MPC: tolerances and iteration limit of
    ``settings``, polished, warm-started, rho adapted at a fixed interval (deterministic),
    then those of ``lmpc.solver_options``."""
    user = parse_solver_options(settings.lmpc_solver_options, LMPC_PARAMETER)
    check_osqp_options(user)
    return dict(verbose=False, eps_abs=settings.lmpc_tol, eps_rel=settings.lmpc_tol, max_iter=settings.lmpc_max_iter,
                polishing=True, warm_starting=True, adaptive_rho=True, rho=OSQP_RHO,
                adaptive_rho_interval=OSQP_ADAPTIVE_RHO_INTERVAL) | user
