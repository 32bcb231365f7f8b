"""The rule sums of the controller, fhat_i = beta_i . mu, ghat_i's omega_i . mu and phi's
1-norm (eqs. 13-15): formed one dot / 1-norm each, or fused into one pass for generated C.

Owns the summation order. Every sum runs from entry 0 up with the accumulator starting at 0,
exactly as CasADi's casadi_dot / casadi_norm_1 do, so both formulations give the same bits;
`rmfc_codegen.build.controller_terms` picks one (`fused_sums`).
"""

from __future__ import annotations

import casadi as ca

# Entries per call of `ordered_sums`'s kernel (the kernel's C grows with it, not with N).
# Paper arm's compiled rhs in the dead zone (gcc -O2 -march=native, CPU time): five separate
# sums 4.1 us; fused, k = 5: 4.2 us (call overhead), 25: 2.9 us, 125: 3.8 us (too long a
# straight line for the CPU to overlap the chains).
SUM_CHUNK = 25


def rule_sum(x: ca.MX, y: ca.MX | None) -> ca.MX:
    """x . y, or the 1-norm of x where y is None (each summed from entry 0 up)."""
    return ca.norm_1(x) if y is None else ca.dot(x, y)


def ordered_sums(terms: list[tuple[ca.MX, ca.MX | None]], length: int) -> list[ca.MX]:
    """`rule_sum(x, y)` for each (x, y) of `terms` (vectors of `length` entries), each summed
    from entry 0 up with the accumulator starting at 0, exactly as casadi_dot / casadi_norm_1
    do (so the same bits), but in one pass: an SX kernel on chunks of k = SUM_CHUNK entries
    (straight-line code with the sums' dependency chains side by side, for the CPU to
    overlap) folded over the chunks with mapaccum, then one on the remaining entries.
    Separate sums run their chains of N dependent adds one after another."""
    vectors: list[ca.MX] = []
    for pair in terms:
        for v in pair:
            if v is not None and all(v is not u for u in vectors):
                vectors.append(v)
    k = min(SUM_CHUNK, length)
    count, rest = divmod(length, k)
    acc = ca.MX.zeros(len(terms))
    if count:
        kernel = _sums_kernel(terms, vectors, k)
        fold = kernel.mapaccum("sums", count) if count > 1 else kernel
        out = fold(acc, *[ca.reshape(v[: count * k], k, count) for v in vectors])
        acc = out[:, -1] if count > 1 else out
    if rest:
        acc = _sums_kernel(terms, vectors, rest)(acc, *[v[count * k :] for v in vectors])
    return [acc[p] for p in range(len(terms))]


def _sums_kernel(
    terms: list[tuple[ca.MX, ca.MX | None]], vectors: list[ca.MX], k: int
) -> ca.Function:
    """(acc, chunk of each vector) -> acc advanced over the chunk's k entries, in order."""
    acc = ca.SX.sym("acc", len(terms))
    syms = [ca.SX.sym(f"v{j}", k) for j in range(len(vectors))]

    def sym(v: ca.MX) -> ca.SX:  # by identity: MX == builds an expression
        return syms[next(j for j, u in enumerate(vectors) if u is v)]

    out = []
    for p, (x, y) in enumerate(terms):
        sx, sy = sym(x), None if y is None else sym(y)
        a = acc[p]
        for j in range(k):
            a = a + (ca.fabs(sx[j]) if sy is None else sx[j] * sy[j])
        out.append(a)
    return ca.Function(f"sums_chunk{k}", [acc] + syms, [ca.vertcat(*out)])


def shared_by_key(values: list[ca.MX], keys: list[ca.MX]) -> list[ca.MX]:
    """values[i], but one expression for joints whose keys are the same expression (the
    grid's shared mu), so that [mu; 1] is built once."""
    out: list[ca.MX] = []
    for i, key in enumerate(keys):
        same = next((j for j in range(i) if keys[j] is key), None)
        out.append(values[i] if same is None else out[same])
    return out
