//! Formulas compiled to postfix bit operations over *sets of worlds*.
//!
//! With the evidence fixed, an observed atom is all-true or all-false across worlds and an action
//! atom is a precomputed bitset (the worlds where that action is true). A formula then evaluates to
//! the bitset of worlds that satisfy it with a few word-wise ops: 76 worlds fit in two `u64`s, so a
//! whole BDD-X query is a few hundred word operations.

use crate::syntax::Formula;

/// Which kind of predicate an atom refers to, with its index in that kind's list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Slot {
    Action(usize),
    Observed(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Op {
    Act(usize),
    Obs(usize),
    Not,
    And(usize),
    Or(usize),
    Imp,
    Iff,
}

pub(crate) fn compile(f: &Formula, slot: &dyn Fn(&str) -> Slot, out: &mut Vec<Op>) {
    match f {
        Formula::Atom { name, .. } => out.push(match slot(name) {
            Slot::Action(a) => Op::Act(a),
            Slot::Observed(o) => Op::Obs(o),
        }),
        Formula::Not(a) => {
            compile(a, slot, out);
            out.push(Op::Not);
        }
        Formula::And(v) | Formula::Or(v) => {
            v.iter().for_each(|g| compile(g, slot, out));
            out.push(if matches!(f, Formula::And(_)) {
                Op::And(v.len())
            } else {
                Op::Or(v.len())
            });
        }
        Formula::Imp(a, b) | Formula::Iff(a, b) => {
            compile(a, slot, out);
            compile(b, slot, out);
            out.push(if matches!(f, Formula::Imp(..)) {
                Op::Imp
            } else {
                Op::Iff
            });
        }
    }
}

/// Evaluates `ops` into `out` (`nwords` words): bit k = formula true in world k.
/// `action_bits[a]` is the world-bitset of action `a`; `obs[o]` the observed truth value.
/// Bits past the last world may be garbage; callers mask with the admissible set.
pub(crate) fn eval_worlds<B: AsRef<[u64]>>(
    ops: &[Op],
    action_bits: &[B],
    obs: &[bool],
    nwords: usize,
    stack: &mut Vec<u64>,
    out: &mut [u64],
) {
    stack.clear();
    for op in ops {
        match *op {
            Op::Act(a) => stack.extend_from_slice(action_bits[a].as_ref()),
            Op::Obs(o) => {
                let v = if obs[o] { u64::MAX } else { 0 };
                stack.extend(std::iter::repeat_n(v, nwords));
            }
            Op::Not => {
                let top = stack.len() - nwords;
                stack[top..].iter_mut().for_each(|w| *w = !*w);
            }
            Op::And(n) | Op::Or(n) => {
                let base = stack.len() - n * nwords;
                for k in 1..n {
                    for i in 0..nwords {
                        let v = stack[base + k * nwords + i];
                        let w = &mut stack[base + i];
                        *w = if matches!(op, Op::And(_)) {
                            *w & v
                        } else {
                            *w | v
                        };
                    }
                }
                stack.truncate(base + nwords);
            }
            Op::Imp | Op::Iff => {
                let base = stack.len() - 2 * nwords;
                for i in 0..nwords {
                    let (a, b) = (stack[base + i], stack[base + nwords + i]);
                    stack[base + i] = if *op == Op::Imp { !a | b } else { !(a ^ b) };
                }
                stack.truncate(base + nwords);
            }
        }
    }
    out.copy_from_slice(&stack[..nwords]);
}

pub(crate) fn bit(words: &[u64], k: usize) -> bool {
    words[k / 64] >> (k % 64) & 1 == 1
}

pub(crate) fn set_bit(words: &mut [u64], k: usize) {
    words[k / 64] |= 1 << (k % 64);
}
