//! mux-ocp: optimal control of an ensemble of plants on matrix Lie groups that share one
//! control channel.
//!
//! The optimal control problem (the paper's ProbFormulation): M plants, plant i with group
//! state g_i in G_i, Euclidean state x_i, control u_i in a convex compact U_i containing 0;
//! g_{t+1} = g_t F(g_t, x_t), x_{t+1} = f(g_t, x_t, u_t); at each step at most m plants get a
//! nonzero control, so the joint control lies in the star U# (the union of the axes
//! U_1 x 0 x ..., 0 x U_2 x ..., for m = 1); state constraints for t = 1..N-1; fixed initial
//! state; fixed (or partly free) final state; cost sum_t l(u_t).
//!
//! Data flows one way: scenario -> ensemble -> NLP -> Ipopt -> trajectory -> verify -> output.
#![warn(missing_docs)]
// Index loops mirror the maths (t, i, k as in the paper); boxed callbacks have long types.
#![allow(clippy::needless_range_loop, clippy::type_complexity)]

// `say!` (one write per message, never a panic) for the modules below
#[macro_use]
pub mod say;

pub mod cli;
pub mod cpu;
pub mod heap;
pub mod ipopt;
pub mod ldl;
pub mod lie;
pub mod mux;
pub mod ocp;
pub mod output;
pub mod par;
pub mod plant;
pub mod scenario;
pub mod traj;
pub mod verify;
