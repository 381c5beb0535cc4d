//! Raw `extern "C"` declarations for Ipopt's C interface (`IpStdCInterface.h`, 3.11 and later).
//! Names follow the header; the safe wrapper lives in `super`. The problem functions are ours,
//! csrc/ipopt_app.cpp (linked as `muxocp_` + the name): the same arguments and results, written
//! on Ipopt's C++ classes so that all problems of a process share one table of registered
//! options instead of registering Ipopt's ~300 options for each.
#![allow(non_camel_case_types, non_snake_case, missing_docs)]

use std::os::raw::{c_char, c_int, c_void};

pub type Number = f64;
pub type Index = c_int;
pub type Int = c_int;
pub type Bool = c_int;
pub type UserDataPtr = *mut c_void;

#[repr(C)]
pub struct IpoptProblemInfo {
    _private: [u8; 0],
}
pub type IpoptProblem = *mut IpoptProblemInfo;

pub type Eval_F_CB =
    extern "C" fn(n: Index, x: *mut Number, new_x: Bool, obj_value: *mut Number, user_data: UserDataPtr) -> Bool;
pub type Eval_Grad_F_CB =
    extern "C" fn(n: Index, x: *mut Number, new_x: Bool, grad_f: *mut Number, user_data: UserDataPtr) -> Bool;
pub type Eval_G_CB =
    extern "C" fn(n: Index, x: *mut Number, new_x: Bool, m: Index, g: *mut Number, user_data: UserDataPtr) -> Bool;
pub type Eval_Jac_G_CB = extern "C" fn(
    n: Index,
    x: *mut Number,
    new_x: Bool,
    m: Index,
    nele_jac: Index,
    iRow: *mut Index,
    jCol: *mut Index,
    values: *mut Number,
    user_data: UserDataPtr,
) -> Bool;
pub type Eval_H_CB = extern "C" fn(
    n: Index,
    x: *mut Number,
    new_x: Bool,
    obj_factor: Number,
    m: Index,
    lambda: *mut Number,
    new_lambda: Bool,
    nele_hess: Index,
    iRow: *mut Index,
    jCol: *mut Index,
    values: *mut Number,
    user_data: UserDataPtr,
) -> Bool;
pub type Intermediate_CB = extern "C" fn(
    alg_mod: Index,
    iter_count: Index,
    obj_value: Number,
    inf_pr: Number,
    inf_du: Number,
    mu: Number,
    d_norm: Number,
    regularization_size: Number,
    alpha_du: Number,
    alpha_pr: Number,
    ls_trials: Index,
    user_data: UserDataPtr,
) -> Bool;

/// MA27's routines as Ipopt's linear-solver loader calls them (HSLLoader.h, Fortran convention).
pub type Ma27ad = extern "C" fn(
    n: *mut c_int,
    nz: *mut c_int,
    irn: *const c_int,
    icn: *const c_int,
    iw: *mut c_int,
    liw: *mut c_int,
    ikeep: *mut c_int,
    iw1: *mut c_int,
    nsteps: *mut c_int,
    iflag: *mut c_int,
    icntl: *mut c_int,
    cntl: *mut f64,
    info: *mut c_int,
    ops: *mut f64,
);
pub type Ma27bd = extern "C" fn(
    n: *mut c_int,
    nz: *mut c_int,
    irn: *const c_int,
    icn: *const c_int,
    a: *mut f64,
    la: *mut c_int,
    iw: *mut c_int,
    liw: *mut c_int,
    ikeep: *mut c_int,
    nsteps: *mut c_int,
    maxfrt: *mut c_int,
    iw1: *mut c_int,
    icntl: *mut c_int,
    cntl: *mut f64,
    info: *mut c_int,
);
pub type Ma27cd = extern "C" fn(
    n: *mut c_int,
    a: *mut f64,
    la: *mut c_int,
    iw: *mut c_int,
    liw: *mut c_int,
    w: *mut f64,
    maxfrt: *mut c_int,
    rhs: *mut f64,
    iw1: *mut c_int,
    nsteps: *mut c_int,
    icntl: *mut c_int,
    info: *mut c_int,
);
pub type Ma27id = extern "C" fn(icntl: *mut c_int, cntl: *mut f64);

unsafe extern "C" {
    /// Ipopt's loader hook: the MA27 routines `linear_solver = ma27` will call.
    pub fn LSL_setMA27(ma27ad: Ma27ad, ma27bd: Ma27bd, ma27cd: Ma27cd, ma27id: Ma27id);
    #[link_name = "muxocp_create_problem"]
    pub fn CreateIpoptProblem(
        n: Index,
        x_L: *mut Number,
        x_U: *mut Number,
        m: Index,
        g_L: *mut Number,
        g_U: *mut Number,
        nele_jac: Index,
        nele_hess: Index,
        index_style: Index,
        eval_f: Eval_F_CB,
        eval_g: Eval_G_CB,
        eval_grad_f: Eval_Grad_F_CB,
        eval_jac_g: Eval_Jac_G_CB,
        eval_h: Eval_H_CB,
    ) -> IpoptProblem;
    #[link_name = "muxocp_free_problem"]
    pub fn FreeIpoptProblem(ipopt_problem: IpoptProblem);
    #[link_name = "muxocp_add_str_option"]
    pub fn AddIpoptStrOption(ipopt_problem: IpoptProblem, keyword: *mut c_char, val: *mut c_char) -> Bool;
    #[link_name = "muxocp_add_num_option"]
    pub fn AddIpoptNumOption(ipopt_problem: IpoptProblem, keyword: *mut c_char, val: Number) -> Bool;
    #[link_name = "muxocp_add_int_option"]
    pub fn AddIpoptIntOption(ipopt_problem: IpoptProblem, keyword: *mut c_char, val: Int) -> Bool;
    #[link_name = "muxocp_open_output_file"]
    pub fn OpenIpoptOutputFile(ipopt_problem: IpoptProblem, file_name: *mut c_char, print_level: Int) -> Bool;
    #[link_name = "muxocp_set_intermediate_callback"]
    pub fn SetIntermediateCallback(ipopt_problem: IpoptProblem, intermediate_cb: Intermediate_CB) -> Bool;
    #[link_name = "muxocp_ipopt_solve"]
    pub fn IpoptSolve(
        ipopt_problem: IpoptProblem,
        x: *mut Number,
        g: *mut Number,
        obj_val: *mut Number,
        mult_g: *mut Number,
        mult_x_L: *mut Number,
        mult_x_U: *mut Number,
        user_data: UserDataPtr,
    ) -> c_int;
}
