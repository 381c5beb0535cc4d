// Ipopt's C interface (IpStdCInterface.h: create a problem, set options, open a log file, set
// the iteration callback, solve, free), written here against Ipopt's C++ classes so that every
// problem of the process shares one table of registered options.
//
// Ipopt's own C interface builds a new IpoptApplication for each problem, and that constructor
// registers all of Ipopt's ~300 options with their descriptions (about 1.2 M instructions,
// 0.25-0.35 ms here), which the application's destructor then frees again: twice per default
// solve (relaxation, then the fixed schedule), more with the improvement rounds. Here the table
// is registered once, by the process's first problem, and every problem gets an application of
// its own around it: its own options list and its own journalist (console plus its log file, closed
// with the problem), as before. The functions keep the C interface's names (with a `muxocp_`
// prefix), arguments, copies and return values; src/ipopt/sys.rs declares them.
//
// No C++ exception leaves these functions: Ipopt's are caught and reported as its C interface
// does (a false return, or a status), anything else ends as an unrecoverable exception status.

#include "IpIpoptApplication.hpp"
#include "IpTNLP.hpp"

#include <cstring>
#include <mutex>
#include <vector>

using namespace Ipopt;

namespace {

typedef int CBool;
typedef void* UserData;
typedef CBool (*EvalF)(Index, Number*, CBool, Number*, UserData);
typedef CBool (*EvalGradF)(Index, Number*, CBool, Number*, UserData);
typedef CBool (*EvalG)(Index, Number*, CBool, Index, Number*, UserData);
typedef CBool (*EvalJacG)(Index, Number*, CBool, Index, Index, Index*, Index*, Number*, UserData);
typedef CBool (*EvalH)(Index, Number*, CBool, Number, Index, Number*, CBool, Index, Index*, Index*,
                       Number*, UserData);
typedef CBool (*Intermediate)(Index, Index, Number, Number, Number, Number, Number, Number, Number,
                              Number, Index, UserData);

// the one table, registered once and kept to the end of the process (never freed: a static
// smart pointer's destructor would free all of it at exit, for nothing)
std::once_flag registered_once;
SmartPtr<RegisteredOptions>* registered = nullptr;

void register_options() {
  std::call_once(registered_once, [] {
    // an application made only to register the options (no console: it never prints)
    SmartPtr<IpoptApplication> first = new IpoptApplication(false, false);
    registered = new SmartPtr<RegisteredOptions>(first->RegOptions());
  });
}

// An application around the shared table: a journalist with the console journal that Ipopt's
// default constructor sets up (its level is set from print_level when the solve starts), and an
// empty options list that checks against the table.
SmartPtr<IpoptApplication> new_application() {
  register_options();
  SmartPtr<Journalist> jnlst = new Journalist();
  SmartPtr<Journal> console = jnlst->AddFileJournal("console", "stdout", J_ITERSUMMARY);
  console->SetPrintLevel(J_DBG, J_NONE);
  SmartPtr<OptionsList> options = new OptionsList(*registered, jnlst);
  return new IpoptApplication(*registered, options, jnlst);
}

}  // namespace

struct MuxocpIpoptProblem {
  Index n, m, nele_jac, nele_hess, index_style;
  std::vector<Number> x_l, x_u, g_l, g_u;
  EvalF eval_f;
  EvalG eval_g;
  EvalGradF eval_grad_f;
  EvalJacG eval_jac_g;
  EvalH eval_h;
  Intermediate intermediate;
  SmartPtr<IpoptApplication> app;
};

namespace {

// The problem as Ipopt's TNLP: bounds from the problem, the starting point and the results
// through the caller's arrays, every evaluation through the caller's callbacks.
class Tnlp : public TNLP {
 public:
  Tnlp(const MuxocpIpoptProblem& p, const Number* x0, const Number* lam0, const Number* zl0,
       const Number* zu0, Number* x, Number* g, Number* obj, Number* lam, Number* zl, Number* zu,
       UserData user)
      : p_(p), x0_(x0), lam0_(lam0), zl0_(zl0), zu0_(zu0), x_(x), g_(g), obj_(obj), lam_(lam),
        zl_(zl), zu_(zu), user_(user) {}

  bool get_nlp_info(Index& n, Index& m, Index& nnz_jac_g, Index& nnz_h_lag,
                    IndexStyleEnum& index_style) {
    n = p_.n;
    m = p_.m;
    nnz_jac_g = p_.nele_jac;
    nnz_h_lag = p_.nele_hess;
    index_style = p_.index_style == 0 ? C_STYLE : FORTRAN_STYLE;
    return true;
  }

  bool get_bounds_info(Index n, Number* x_l, Number* x_u, Index m, Number* g_l, Number* g_u) {
    copy(p_.x_l.data(), x_l, n);
    copy(p_.x_u.data(), x_u, n);
    copy(p_.g_l.data(), g_l, m);
    copy(p_.g_u.data(), g_u, m);
    return true;
  }

  bool get_starting_point(Index n, bool init_x, Number* x, bool init_z, Number* z_L, Number* z_U,
                          Index m, bool init_lambda, Number* lambda) {
    if (init_x) copy(x0_, x, n);
    if (init_z) {
      if (!zl0_ || !zu0_) return false;
      copy(zl0_, z_L, n);
      copy(zu0_, z_U, n);
    }
    if (init_lambda) {
      if (!lam0_) return false;
      copy(lam0_, lambda, m);
    }
    return true;
  }

  bool eval_f(Index n, const Number* x, bool new_x, Number& obj_value) {
    return p_.eval_f(n, const_cast<Number*>(x), new_x, &obj_value, user_) != 0;
  }

  bool eval_grad_f(Index n, const Number* x, bool new_x, Number* grad_f) {
    return p_.eval_grad_f(n, const_cast<Number*>(x), new_x, grad_f, user_) != 0;
  }

  bool eval_g(Index n, const Number* x, bool new_x, Index m, Number* g) {
    return p_.eval_g(n, const_cast<Number*>(x), new_x, m, g, user_) != 0;
  }

  bool eval_jac_g(Index n, const Number* x, bool new_x, Index m, Index nele_jac, Index* iRow,
                  Index* jCol, Number* values) {
    return p_.eval_jac_g(n, const_cast<Number*>(x), new_x, m, nele_jac, iRow, jCol, values,
                         user_) != 0;
  }

  bool eval_h(Index n, const Number* x, bool new_x, Number obj_factor, Index m,
              const Number* lambda, bool new_lambda, Index nele_hess, Index* iRow, Index* jCol,
              Number* values) {
    return p_.eval_h(n, const_cast<Number*>(x), new_x, obj_factor, m,
                     const_cast<Number*>(lambda), new_lambda, nele_hess, iRow, jCol, values,
                     user_) != 0;
  }

  void finalize_solution(SolverReturn, Index n, const Number* x, const Number* z_L,
                         const Number* z_U, Index m, const Number* g, const Number* lambda,
                         Number obj_value, const IpoptData*, IpoptCalculatedQuantities*) {
    copy(x, x_, n);
    copy(z_L, zl_, n);
    copy(z_U, zu_, n);
    copy(g, g_, m);
    copy(lambda, lam_, m);
    if (obj_) *obj_ = obj_value;
  }

  bool intermediate_callback(AlgorithmMode mode, Index iter, Number obj_value, Number inf_pr,
                             Number inf_du, Number mu, Number d_norm, Number regularization_size,
                             Number alpha_du, Number alpha_pr, Index ls_trials, const IpoptData*,
                             IpoptCalculatedQuantities*) {
    if (!p_.intermediate) return true;
    return p_.intermediate(static_cast<Index>(mode), iter, obj_value, inf_pr, inf_du, mu, d_norm,
                           regularization_size, alpha_du, alpha_pr, ls_trials, user_) != 0;
  }

 private:
  // n values from `from` to `to`, where both are there
  static void copy(const Number* from, Number* to, Index n) {
    if (from && to && n > 0) std::memcpy(to, from, sizeof(Number) * static_cast<size_t>(n));
  }

  const MuxocpIpoptProblem& p_;
  const Number *x0_, *lam0_, *zl0_, *zu0_;
  Number *x_, *g_, *obj_, *lam_, *zl_, *zu_;
  UserData user_;
};

// f's answer as the C interface's Bool; false when it throws
template <class F>
CBool guarded(F f) {
  try {
    return f() ? 1 : 0;
  } catch (...) {
    return 0;
  }
}

}  // namespace

extern "C" {

// CreateIpoptProblem: the sizes, copies of the bounds, the callbacks; null when the sizes are
// negative, a bound array is missing where its size is not zero, or the setup fails.
MuxocpIpoptProblem* muxocp_create_problem(Index n, Number* x_L, Number* x_U, Index m,
                                          Number* g_L, Number* g_U, Index nele_jac,
                                          Index nele_hess, Index index_style, EvalF eval_f,
                                          EvalG eval_g, EvalGradF eval_grad_f,
                                          EvalJacG eval_jac_g, EvalH eval_h) {
  if (n < 1 || m < 0 || nele_jac < 0 || nele_hess < 0 || !eval_f || !eval_grad_f ||
      (m > 0 && (!eval_g || !eval_jac_g)) || !x_L || !x_U || (m > 0 && (!g_L || !g_U)))
    return nullptr;
  try {
    MuxocpIpoptProblem* p = new MuxocpIpoptProblem();
    p->n = n;
    p->m = m;
    p->nele_jac = nele_jac;
    p->nele_hess = nele_hess;
    p->index_style = index_style;
    p->x_l.assign(x_L, x_L + n);
    p->x_u.assign(x_U, x_U + n);
    if (m > 0) {
      p->g_l.assign(g_L, g_L + m);
      p->g_u.assign(g_U, g_U + m);
    }
    p->eval_f = eval_f;
    p->eval_g = eval_g;
    p->eval_grad_f = eval_grad_f;
    p->eval_jac_g = eval_jac_g;
    p->eval_h = eval_h;
    p->intermediate = nullptr;
    p->app = new_application();
    return p;
  } catch (...) {
    return nullptr;
  }
}

// FreeIpoptProblem: the problem and its application (which closes its log file).
void muxocp_free_problem(MuxocpIpoptProblem* p) {
  try {
    delete p;
  } catch (...) {
  }
}

// AddIpoptStrOption / AddIpoptNumOption / AddIpoptIntOption: false when Ipopt rejects the option
// (it says why on the console journal).
CBool muxocp_add_str_option(MuxocpIpoptProblem* p, char* keyword, char* val) {
  return guarded([&] { return p->app->Options()->SetStringValue(keyword, val); });
}

CBool muxocp_add_num_option(MuxocpIpoptProblem* p, char* keyword, Number val) {
  return guarded([&] { return p->app->Options()->SetNumericValue(keyword, val); });
}

CBool muxocp_add_int_option(MuxocpIpoptProblem* p, char* keyword, Index val) {
  return guarded([&] { return p->app->Options()->SetIntegerValue(keyword, val); });
}

// OpenIpoptOutputFile: Ipopt's output at this print level to the file as well.
CBool muxocp_open_output_file(MuxocpIpoptProblem* p, char* file_name, Index print_level) {
  return guarded([&] { return p->app->OpenOutputFile(file_name, static_cast<EJournalLevel>(print_level)); });
}

// SetIntermediateCallback: called after every iteration; a false return stops the solve.
CBool muxocp_set_intermediate_callback(MuxocpIpoptProblem* p, Intermediate cb) {
  p->intermediate = cb;
  return 1;
}

// IpoptSolve: options read (and the option file, ipopt.opt, if there is one), then the solve
// from x (and, where given, the multipliers: they start a warm start); the solution comes back
// in the same arrays. Returns Ipopt's ApplicationReturnStatus.
int muxocp_ipopt_solve(MuxocpIpoptProblem* p, Number* x, Number* g, Number* obj_val,
                       Number* mult_g, Number* mult_x_L, Number* mult_x_U, UserData user_data) {
  SmartPtr<Journalist> jnlst;
  try {
    jnlst = p->app->Jnlst();
    ApplicationReturnStatus status = p->app->Initialize();
    if (status != Solve_Succeeded) return status;
    if (!x) {
      jnlst->Printf(J_ERROR, J_MAIN, "Error: Array x with starting point information is NULL.");
      return Invalid_Problem_Definition;
    }
    // the starting point is copied: the same arrays take the solution
    std::vector<Number> x0(x, x + p->n);
    std::vector<Number> lam0, zl0, zu0;
    if (mult_g) lam0.assign(mult_g, mult_g + p->m);
    if (mult_x_L) zl0.assign(mult_x_L, mult_x_L + p->n);
    if (mult_x_U) zu0.assign(mult_x_U, mult_x_U + p->n);
    SmartPtr<TNLP> tnlp =
        new Tnlp(*p, x0.data(), mult_g ? lam0.data() : nullptr, mult_x_L ? zl0.data() : nullptr,
                 mult_x_U ? zu0.data() : nullptr, x, g, obj_val, mult_g, mult_x_L, mult_x_U,
                 user_data);
    return p->app->OptimizeTNLP(tnlp);
  } catch (IpoptException& exc) {
    if (IsValid(jnlst)) exc.ReportException(*jnlst, J_ERROR);
    return Unrecoverable_Exception;
  } catch (...) {
    return Unrecoverable_Exception;
  }
}

}  // extern "C"
