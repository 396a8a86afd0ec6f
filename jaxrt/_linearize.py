"""Reverse mode through ``lax.cond`` without copying the conditional's operands as residuals.

JAX linearizes a ``cond`` (``jax._src.lax.control_flow.conditionals._cond_linearize``) with
``allow_fwds=False``: every primal value the tangent branches need is returned by the primal
conditional as a residual output, the operands it was given included. Inside a ``lax.scan``
(the integrator's chunks, ``jaxrt._integrator._chunked``) each such output is a new array per
iteration, which the scan stacks: a copy of each chunk's rays (written, then sliced back in the
backward pass), though the scan already holds them as its inputs and forwards residuals that are
its inputs (``allow_fwds`` for consts and ``xs``).

:func:`forwarding_operands` swaps in a rule that linearizes each branch with ``allow_fwds`` on
its operands: a residual that is one of the conditional's own operands is passed to the tangent
conditional as that operand, not routed through the primal one, so an enclosing scan forwards
it too. The values and derivatives are the same, to the bit (``tests/test_linearize.py``).
Measured on the bundled glass scene (256x256, spp 4; one process, both programs, calls
interleaved, 14 rounds): ``value_and_grad`` takes 0.89x the time w.r.t. the reflectances,
0.955x with ``eta`` too; mirrors 0.97x.

The swap lasts while the integrator traces (JAX looks the rule up when a conditional, or the
scan around it, is linearized), so only jaxrt's own conditionals use it; where JAX's internals
differ from what the rule was written against (a different JAX), nothing is swapped.
"""

from __future__ import annotations

import contextlib
import functools
import threading

_lock = threading.RLock()


def _internals():
    """JAX's pieces the rule uses, or ``None`` where they are not as expected."""
    try:
        import inspect

        from jax._src import core, util
        from jax._src import linear_util as lu
        from jax._src.interpreters import ad
        from jax._src.interpreters import partial_eval as pe
        from jax._src.lax.control_flow import conditionals as C

        ad.primitive_linearizations[C.cond_p]
        if "allow_fwds" not in inspect.signature(ad.linearize_jaxpr).parameters:
            return None
        for name in ("_merge_branch_residuals", "_join_cond_outputs", "_join_cond_pe_staged_jaxpr_inputs"):
            getattr(C, name)
        return core, util, lu, ad, pe, C
    except (ImportError, AttributeError, KeyError, TypeError, ValueError):
        return None


def _rule(jax_rule, internals):
    core, util, lu, ad, pe, C = internals

    def linearize(is_vjp, nzs, *primals_in, branches, **params):
        idx_nz, *nzs = nzs
        ops = primals_in[1:]
        if idx_nz:
            return jax_rule(is_vjp, [idx_nz, *nzs], *primals_in, branches=branches, **params)
        nzs_out = [ad.linearize_jaxpr(j, nzs, allow_fwds=False, is_vjp=is_vjp)[2] for j in branches]
        nzs_out = [any(z) for z in zip(*nzs_out)]
        lin = []
        for j in branches:
            allow = [False] * len(j.consts) + [True] * len(j.jaxpr.invars)  # operands, not consts
            pj, nres, _, fwds, tj = ad.linearize_jaxpr(j, nzs, instantiate=nzs_out, allow_fwds=allow, is_vjp=is_vjp)
            lin.append((pj, nres, [None if f is None else f - len(j.consts) for f in fwds], tj))
        fwd_ops = sorted({f for *_, fwds, _ in lin for f in fwds if f is not None})
        if not fwd_ops:
            return jax_rule(is_vjp, [idx_nz, *nzs], *primals_in, branches=branches, **params)
        slot = {f: k for k, f in enumerate(fwd_ops)}
        fwd_avals = [core.typeof(ops[f]) for f in fwd_ops]
        primal_jaxprs, tangent_jaxprs, branch_res_avals = [], [], []
        for pj, nres, fwds, tj in lin:
            res_avals = pj.out_avals[len(pj.out_avals) - nres:]
            tan_avals = tj.in_avals[len(fwds):]

            def tangent(*args, tj=tj, fwds=fwds, nres=nres):
                res, fwd, tans = util.split_list(args, [nres, len(fwd_ops)])
                res = iter(res)
                full = [fwd[slot[f]] if f is not None else next(res) for f in fwds]
                return core.eval_jaxpr(tj.jaxpr, tj.consts, *full, *tans)

            avals = [*res_avals, *fwd_avals, *tan_avals]
            fun = lu.wrap_init(tangent, debug_info=tj.jaxpr.debug_info.with_unknown_names())
            jaxpr, _, consts = pe.trace_to_jaxpr_dynamic(fun, avals)
            primal_jaxprs.append(pj)
            tangent_jaxprs.append(pe.close_jaxpr(pe.convert_constvars_jaxpr(jaxpr)) if consts else
                                  core.ClosedJaxpr(jaxpr, ()))
            branch_res_avals.append(res_avals)
            if consts:  # the traced tangent closed over values: not expected; let JAX do it
                return jax_rule(is_vjp, [idx_nz, *nzs], *primals_in, branches=branches, **params)
        all_res_avals, res_per_branch = C._merge_branch_residuals(branch_res_avals)
        primal_jaxprs = C._join_cond_outputs(primal_jaxprs, all_res_avals, res_per_branch, len(nzs_out))
        tangent_jaxprs = C._join_cond_pe_staged_jaxpr_inputs(tangent_jaxprs, all_res_avals, res_per_branch)
        tangent_avals_out = [a.to_tangent_aval() for a in branches[0].out_avals]
        out = C.cond_p.bind(*primals_in, branches=tuple(primal_jaxprs), **params)
        primals, res = util.split_list(out, [len(nzs_out)])

        def tangent_fun(res, *tangents_in):
            idx, *rest = res
            res, fwd = util.split_list(rest, [len(rest) - len(fwd_ops)])
            nz = [t for t in tangents_in if not isinstance(t, ad.Zero)]
            outs = iter(C.cond_p.bind(idx, *res, *fwd, *nz, branches=tuple(tangent_jaxprs), **params))
            return [next(outs) if z else ad.Zero(a) for a, z in zip(tangent_avals_out, nzs_out)]

        return primals, nzs_out, [primals_in[0], *res, *(ops[f] for f in fwd_ops)], tangent_fun

    return linearize


_active = [0, None]  # nesting depth, JAX's rule while swapped


@contextlib.contextmanager
def forwarding_operands():
    """While active, ``lax.cond`` is linearized with its operand residuals forwarded (module
    docstring). Re-entrant; a no-op where JAX's internals are not the expected ones. Either rule
    gives the same program's values and derivatives, so tracing in another thread at the same
    time is still correct (it may get either rule)."""
    internals = _internals()
    if internals is None:
        yield False
        return
    ad, C = internals[3], internals[5]
    with _lock:
        if _active[0] == 0:
            _active[1] = ad.primitive_linearizations[C.cond_p]
            ad.primitive_linearizations[C.cond_p] = _rule(_active[1], internals)
        _active[0] += 1
    try:
        yield True
    finally:
        with _lock:
            _active[0] -= 1
            if _active[0] == 0:
                ad.primitive_linearizations[C.cond_p] = _active[1]
                _active[1] = None


def forwarding(fn):
    """``fn`` traced under :func:`forwarding_operands`."""

    @functools.wraps(fn)
    def traced(*args, **kwargs):
        with forwarding_operands():
            return fn(*args, **kwargs)

    return traced
