// Vectorized replacements for the DenseVector operations Ipopt 3.11 spends its vector time in.
// See src/ipopt/dense.rs for why and how they replace Ipopt's own (build.rs weakens those in a
// copy of libipopt.a). Every element gets the same operations in the same order as Ipopt's
// loops, so the results are the same bits; only several elements are done at a time (the loops
// are compiled for AVX and for the baseline, chosen once at run time). Built with
// -ffp-contract=off: a multiply and an add stay two roundings, as in Debian's build.
#include "IpDenseVector.hpp"

#include <atomic>

extern "C" {
// src/ipopt/dense.rs: whether a loop of n elements is cut in two halves (mux-ocp's one
// setting, for its level-1 routines too); job(ctx, 0, k) and job(ctx, k, n) for a k near
// n / 2, the second on mux-ocp's helper thread when it is free, both here otherwise
bool muxocp_split_wanted(Ipopt::Index n);
void muxocp_split_halves(Ipopt::Index n, void (*job)(void*, Ipopt::Index, Ipopt::Index), void* ctx);
}

namespace {

using Ipopt::Index;
using Ipopt::Number;

// y_i <- [a v1_i] + [b v2_i] + [c y_i], each bracket present when its flag is set; the sum is
// taken left to right as Ipopt writes it. With no bracket at all y_i <- 0.
template <bool A, bool B, bool C>
inline __attribute__((always_inline)) void two_body(Index n, Number a, const Number* v1, Number b,
                                                     const Number* v2, Number c, Number* y)
{
#pragma GCC ivdep
   for (Index i = 0; i < n; i++) {
      Number s;
      if (A && B) {
         s = a * v1[i] + b * v2[i];
      } else if (A) {
         s = a * v1[i];
      } else if (B) {
         s = b * v2[i];
      }
      if (C) {
         y[i] = (A || B) ? s + c * y[i] : c * y[i];
      } else {
         y[i] = (A || B) ? s : 0.;
      }
   }
}

template <bool A, bool B, bool C>
__attribute__((target("avx"))) void two_avx(Index n, Number a, const Number* v1, Number b,
                                           const Number* v2, Number c, Number* y)
{
   two_body<A, B, C>(n, a, v1, b, v2, c, y);
}

template <bool A, bool B, bool C>
void two_base(Index n, Number a, const Number* v1, Number b, const Number* v2, Number c, Number* y)
{
   two_body<A, B, C>(n, a, v1, b, v2, c, y);
}

// Whether to run the AVX forms: set by mux-ocp (src/ipopt/dense.rs) from its own CPU check
// before Ipopt runs; the baseline forms until then
std::atomic<bool> use_avx(false);

bool avx()
{
   return use_avx.load(std::memory_order_relaxed);
}

// Whether to cut a loop in two halves, one per thread (never below 16 elements: each half
// has some, and the reductions keep one result per half)
bool split(Index n)
{
   return muxocp_split_wanted(n);
}

template <bool A, bool B, bool C>
void two_one(Index n, Number a, const Number* v1, Number b, const Number* v2, Number c, Number* y)
{
   if (avx()) {
      two_avx<A, B, C>(n, a, v1, b, v2, c, y);
   } else {
      two_base<A, B, C>(n, a, v1, b, v2, c, y);
   }
}

// Each element is done alone, so the two halves give the bits of the whole loop
template <bool A, bool B, bool C>
struct TwoJob {
   Number a, b, c;
   const Number* v1;
   const Number* v2;
   Number* y;
   static void run(void* p, Index lo, Index hi)
   {
      const TwoJob* t = static_cast<const TwoJob*>(p);
      two_one<A, B, C>(hi - lo, t->a, A ? t->v1 + lo : t->v1, t->b, B ? t->v2 + lo : t->v2, t->c,
                       t->y + lo);
   }
};

template <bool A, bool B, bool C>
void two(Index n, Number a, const Number* v1, Number b, const Number* v2, Number c, Number* y)
{
   if (split(n)) {
      TwoJob<A, B, C> job = {a, b, c, v1, v2, y};
      muxocp_split_halves(n, &TwoJob<A, B, C>::run, &job);
      return;
   }
   two_one<A, B, C>(n, a, v1, b, v2, c, y);
}

// Four lanes; on a CPU without AVX the compiler does them as two pairs.
typedef Number v4 __attribute__((vector_size(32)));
typedef long long m4 __attribute__((vector_size(32)));

// v <- p[0..4] (unaligned)
#define LOAD4(v, p) __builtin_memcpy(&(v), (p), sizeof(v4))

// Ipopt's fraction to the boundary, one element after the other: min of 1 and, over the i with
// d_i < 0, of (-tau / d_i) x_i, the running minimum kept as `alpha < r ? alpha : r`.
inline __attribute__((always_inline)) Number frac_seq(Index from, Index n, Number alpha, Number tau,
                                                      const Number* x, const Number* d)
{
   for (Index i = from; i < n; i++) {
      if (d[i] < 0.) {
         const Number r = -tau / d[i] * x[i];
         alpha = alpha < r ? alpha : r;
      }
   }
   return alpha;
}

// The same four elements at a time, each lane keeping the running minimum of its elements. For
// numbers the order of the comparisons does not change a minimum; it can change which zero
// (+0 or -0) is the minimum and what a NaN candidate leads to (a NaN is kept until the next
// candidate replaces it), so a zero or NaN result is computed again in Ipopt's order.
// The running minima of four lanes and then of the elements after them (n >= 4), combined in
// a running minimum from 1; *nan_met says whether a lane met a NaN candidate
inline __attribute__((always_inline)) Number frac_lanes(Index n, Number tau, const Number* x,
                                                        const Number* d, bool* nan_met)
{
   const Number mt = -tau;
   const v4 vmt = {mt, mt, mt, mt};
   const v4 zero = {0., 0., 0., 0.};
   v4 acc = {1., 1., 1., 1.};
   m4 nan = {0, 0, 0, 0};
   Index i = 0;
   for (; i + 4 <= n; i += 4) {
      v4 dv, xv;
      LOAD4(dv, d + i);
      LOAD4(xv, x + i);
      const v4 r = vmt / dv * xv;
      const m4 neg = dv < zero;
      nan |= neg & (r != r);
      acc = (neg & ~(acc < r)) ? r : acc;
   }
   Number alpha = 1.;
   for (int k = 0; k < 4; k++) {
      alpha = alpha < acc[k] ? alpha : acc[k];
   }
   *nan_met = (nan[0] | nan[1] | nan[2] | nan[3]) != 0;
   return frac_seq(i, n, alpha, tau, x, d);
}

inline __attribute__((always_inline)) Number frac_body(Index n, Number tau, const Number* x,
                                                       const Number* d)
{
   if (n < 8) {
      return frac_seq(0, n, 1., tau, x, d);
   }
   bool nan_met;
   const Number alpha = frac_lanes(n, tau, x, d, &nan_met);
   if (alpha == 0. || alpha != alpha || nan_met) {
      return frac_seq(0, n, 1., tau, x, d);
   }
   return alpha;
}

// The smallest x_i as Ipopt finds it: m = x_0, then `x_i < m ? x_i : m`; n >= 1.
inline __attribute__((always_inline)) Number min_seq(Index from, Index n, Number m, const Number* x)
{
   for (Index i = from; i < n; i++) {
      m = x[i] < m ? x[i] : m;
   }
   return m;
}

// The same in four lanes. A NaN x_0 stays the answer and other NaNs are passed over in both; a
// zero minimum is found again in Ipopt's order (which of +0 and -0 comes first).
inline __attribute__((always_inline)) Number min_body(Index n, const Number* x)
{
   Number m = x[0];
   if (n < 8) {
      return min_seq(1, n, m, x);
   }
   v4 acc = {m, m, m, m};
   Index i = 0;
   for (; i + 4 <= n; i += 4) {
      v4 v;
      LOAD4(v, x + i);
      acc = v < acc ? v : acc;
   }
   for (int k = 0; k < 4; k++) {
      m = acc[k] < m ? acc[k] : m;
   }
   m = min_seq(i, n, m, x);
   return m == 0. ? min_seq(1, n, x[0], x) : m;
}

// y_i <- y_i * x_i (Div: y_i / x_i)
template <bool Div>
inline __attribute__((always_inline)) void mul_body(Index n, Number* y, const Number* x)
{
#pragma GCC ivdep
   for (Index i = 0; i < n; i++) {
      y[i] = Div ? y[i] / x[i] : y[i] * x[i];
   }
}

__attribute__((target("avx"))) Number frac_avx(Index n, Number tau, const Number* x, const Number* d)
{
   return frac_body(n, tau, x, d);
}
Number frac_base(Index n, Number tau, const Number* x, const Number* d)
{
   return frac_body(n, tau, x, d);
}
__attribute__((target("avx"))) Number frac_lanes_avx(Index n, Number tau, const Number* x,
                                                      const Number* d, bool* nan_met)
{
   return frac_lanes(n, tau, x, d, nan_met);
}
Number frac_lanes_base(Index n, Number tau, const Number* x, const Number* d, bool* nan_met)
{
   return frac_lanes(n, tau, x, d, nan_met);
}

// The fraction to the boundary in two halves: for numbers the minimum of the two halves'
// minima is the whole one's; a zero or NaN anywhere is done again in Ipopt's order, as in
// frac_body
struct FracJob {
   Number tau;
   const Number* x;
   const Number* d;
   Number alpha[2];
   bool nan_met[2];
   static void run(void* p, Index lo, Index hi)
   {
      FracJob* t = static_cast<FracJob*>(p);
      const int k = lo == 0 ? 0 : 1;
      t->alpha[k] = avx() ? frac_lanes_avx(hi - lo, t->tau, t->x + lo, t->d + lo, &t->nan_met[k])
                          : frac_lanes_base(hi - lo, t->tau, t->x + lo, t->d + lo, &t->nan_met[k]);
   }
};

Number frac(Index n, Number tau, const Number* x, const Number* d)
{
   if (split(n)) {
      FracJob job = {tau, x, d, {1., 1.}, {false, false}};
      muxocp_split_halves(n, &FracJob::run, &job);
      const Number a0 = job.alpha[0], a1 = job.alpha[1];
      const Number alpha = a0 < a1 ? a0 : a1;
      if (a0 != a0 || a1 != a1 || job.nan_met[0] || job.nan_met[1] || alpha == 0.) {
         return frac_seq(0, n, 1., tau, x, d);
      }
      return alpha;
   }
   return avx() ? frac_avx(n, tau, x, d) : frac_base(n, tau, x, d);
}
__attribute__((target("avx"))) Number min_avx(Index n, const Number* x)
{
   return min_body(n, x);
}
Number min_base(Index n, const Number* x)
{
   return min_body(n, x);
}
template <bool Div>
__attribute__((target("avx"))) void mul_avx(Index n, Number* y, const Number* x)
{
   mul_body<Div>(n, y, x);
}
template <bool Div>
void mul_base(Index n, Number* y, const Number* x)
{
   mul_body<Div>(n, y, x);
}
template <bool Div>
void mul_one(Index n, Number* y, const Number* x)
{
   if (avx()) {
      mul_avx<Div>(n, y, x);
   } else {
      mul_base<Div>(n, y, x);
   }
}

template <bool Div>
struct MulJob {
   Number* y;
   const Number* x;
   static void run(void* p, Index lo, Index hi)
   {
      const MulJob* t = static_cast<const MulJob*>(p);
      mul_one<Div>(hi - lo, t->y + lo, t->x + lo);
   }
};

template <bool Div>
void mul(Index n, Number* y, const Number* x)
{
   if (split(n)) {
      MulJob<Div> job = {y, x};
      muxocp_split_halves(n, &MulJob<Div>::run, &job);
      return;
   }
   mul_one<Div>(n, y, x);
}

}  // namespace

extern "C" {
// Ipopt's own code of the five methods, under the names build.rs gives it (a member function
// takes its object as the first argument): the cases not vectorized here go to it
void muxocp_ipopt_AddTwoVectorsImpl(Ipopt::DenseVector*, Ipopt::Number, const Ipopt::Vector&,
                                    Ipopt::Number, const Ipopt::Vector&, Ipopt::Number);
Ipopt::Number muxocp_ipopt_FracToBoundImpl(const Ipopt::DenseVector*, const Ipopt::Vector&,
                                           Ipopt::Number);
Ipopt::Number muxocp_ipopt_MinImpl(const Ipopt::DenseVector*);
void muxocp_ipopt_ElementWiseMultiplyImpl(Ipopt::DenseVector*, const Ipopt::Vector&);
void muxocp_ipopt_ElementWiseDivideImpl(Ipopt::DenseVector*, const Ipopt::Vector&);
}

namespace Ipopt {

// Only vectors that hold their n values (not one value for all, `homogeneous_`) are done here;
// the other cases are Ipopt's own code.

void DenseVector::AddTwoVectorsImpl(Number a, const Vector& v1, Number b, const Vector& v2, Number c)
{
   const DenseVector* d1 = static_cast<const DenseVector*>(&v1);
   const DenseVector* d2 = static_cast<const DenseVector*>(&v2);
   // a zero factor leaves its vector unread, a zero c leaves y unread. Ipopt's case a = 0,
   // b = 1, c = 1 is its own: it adds v2 n times (a loop around its daxpy)
   const bool mine = (a == 0. || !d1->homogeneous_) && (b == 0. || !d2->homogeneous_) &&
                     (c == 0. || !homogeneous_) && !(a == 0. && b == 1. && c == 1.);
   if (!mine) {
      muxocp_ipopt_AddTwoVectorsImpl(this, a, v1, b, v2, c);
      return;
   }
   Number* y = values_allocated();
   homogeneous_ = false;
   const Index n = Dim();
   const Number* x1 = a != 0. ? d1->values_ : 0;
   const Number* x2 = b != 0. ? d2->values_ : 0;
   switch ((a != 0. ? 4 : 0) | (b != 0. ? 2 : 0) | (c != 0. ? 1 : 0)) {
   case 0: two<false, false, false>(n, a, x1, b, x2, c, y); break;
   case 1: two<false, false, true>(n, a, x1, b, x2, c, y); break;
   case 2: two<false, true, false>(n, a, x1, b, x2, c, y); break;
   case 3: two<false, true, true>(n, a, x1, b, x2, c, y); break;
   case 4: two<true, false, false>(n, a, x1, b, x2, c, y); break;
   case 5: two<true, false, true>(n, a, x1, b, x2, c, y); break;
   case 6: two<true, true, false>(n, a, x1, b, x2, c, y); break;
   default: two<true, true, true>(n, a, x1, b, x2, c, y); break;
   }
   initialized_ = true;
}

Number DenseVector::FracToBoundImpl(const Vector& delta, Number tau) const
{
   const DenseVector* dd = static_cast<const DenseVector*>(&delta);
   if (homogeneous_ || dd->homogeneous_) {
      return muxocp_ipopt_FracToBoundImpl(this, delta, tau);
   }
   return frac(Dim(), tau, values_, dd->values_);
}

Number DenseVector::MinImpl() const
{
   const Index n = Dim();
   if (n == 0 || homogeneous_) {
      return muxocp_ipopt_MinImpl(this);
   }
   return avx() ? min_avx(n, values_) : min_base(n, values_);
}

void DenseVector::ElementWiseMultiplyImpl(const Vector& x)
{
   const DenseVector* dx = static_cast<const DenseVector*>(&x);
   if (homogeneous_ || dx->homogeneous_) {
      muxocp_ipopt_ElementWiseMultiplyImpl(this, x);
      return;
   }
   mul<false>(Dim(), values_, dx->values_);
}

void DenseVector::ElementWiseDivideImpl(const Vector& x)
{
   const DenseVector* dx = static_cast<const DenseVector*>(&x);
   if (homogeneous_ || dx->homogeneous_) {
      muxocp_ipopt_ElementWiseDivideImpl(this, x);
      return;
   }
   mul<true>(Dim(), values_, dx->values_);
}

}  // namespace Ipopt

// ---- The comparison with Ipopt's own definitions (the unit test in src/ipopt/dense.rs) ----

#include <cmath>
#include <cstdio>
#include <cstring>
#include <vector>

extern "C" {
void muxocp_dense_vector_use_avx(int on);
int muxocp_dense_vector_selftest(int cpu_avx, char* msg, int len);
}

// AVX forms on (the CPU has AVX) or off
void muxocp_dense_vector_use_avx(int on)
{
   use_avx.store(on != 0, std::memory_order_relaxed);
}



namespace {

using Ipopt::DenseVector;
using Ipopt::DenseVectorSpace;
using Ipopt::SmartPtr;

struct Rng {
   unsigned long long s;
   double uniform()  // in [-1, 1)
   {
      s = s * 6364136223846793005ULL + 1442695040888963407ULL;
      return (double)(s >> 11) / 4503599627370496.0 - 1.0;
   }
   // signed values over six decades, with zeros of both signs, ones and exact ties
   double value()
   {
      const double u = uniform();
      if (u < -0.9) return 0.0;
      if (u < -0.85) return -0.0;
      if (u < -0.8) return 1.0;
      if (u < -0.75) return -0.5;
      return uniform() * std::pow(10.0, (int)(3.0 * uniform()));
   }
};

bool same_number(double p, double q)
{
   unsigned long long a, b;
   std::memcpy(&a, &p, 8);
   std::memcpy(&b, &q, 8);
   return a == b || (p != p && q != q);
}

bool same_vector(const DenseVector& p, const DenseVector& q)
{
   if (p.IsHomogeneous() != q.IsHomogeneous()) return false;
   if (p.IsHomogeneous()) return same_number(p.Scalar(), q.Scalar());
   for (Index i = 0; i < p.Dim(); i++) {
      if (!same_number(p.Values()[i], q.Values()[i])) return false;
   }
   return true;
}

struct Case {
   SmartPtr<DenseVectorSpace> space;
   Rng rng;
   // a vector of this space: one value for all (homogeneous) or n values
   SmartPtr<DenseVector> make(bool homogeneous, double scale = 1.0)
   {
      SmartPtr<DenseVector> v = space->MakeNewDenseVector();
      if (homogeneous) {
         v->Set(scale * rng.value());
      } else {
         std::vector<double> x(space->Dim() + 1);
         for (double& e : x) e = scale * rng.value();
         v->SetValues(x.data());
      }
      return v;
   }
   SmartPtr<DenseVector> copy(const DenseVector& v)
   {
      SmartPtr<DenseVector> c = space->MakeNewDenseVector();
      c->Copy(v);
      return c;
   }
};

int compare_all(char* msg, int len, int earlier, const char* form);

}  // namespace

// The number of results of the five methods here that differ from Ipopt's own (every size,
// coefficient and homogeneity tried, in the baseline forms and, if cpu_avx, the AVX forms), the
// first described in msg.
int muxocp_dense_vector_selftest(int cpu_avx, char* msg, int len)
{
   const bool was = avx();
   int bad = 0;
   for (bool on : {false, true}) {
      if (on && !cpu_avx) continue;
      use_avx.store(on);
      bad += compare_all(msg, len, bad, on ? "AVX" : "baseline");
   }
   use_avx.store(was);
   return bad;
}

namespace {

// compare_all: the comparisons, in the forms `form` names; `earlier` mismatches were found
// before (only the first is described)
int compare_all(char* msg, int len, int earlier, const char* form)
{
   int bad = 0;
   auto fail = [&](const char* what, Index n, int k) {
      if (earlier + bad++ == 0)
         std::snprintf(msg, len, "%s (%s) differs from Ipopt's (n %d, case %d)", what, form, n, k);
   };
   const Index sizes[] = {0, 1, 2, 3, 4, 5, 7, 8, 9, 16, 17, 33, 1001};
   const double coefs[] = {0.0, 1.0, -1.0, 0.37, -2.5};
   for (Index n : sizes) {
      Case t{new DenseVectorSpace(n), Rng{0x9e3779b97f4a7c15ULL + (unsigned long long)n}};
      int k = 0;
      for (int h = 0; h < 8; h++) {
         for (double a : coefs) {
            for (double b : coefs) {
               for (double c : coefs) {
                  k++;
                  SmartPtr<DenseVector> y = t.make(h & 1), v1 = t.make(h & 2), v2 = t.make(h & 4);
                  SmartPtr<DenseVector> z = t.copy(*y);
                  y->AddTwoVectors(a, *v1, b, *v2, c);
                  muxocp_ipopt_AddTwoVectorsImpl(GetRawPtr(z), a, *v1, b, *v2, c);
                  if (!same_vector(*y, *z)) fail("AddTwoVectors", n, k);
                  // y itself (holding its n values) as the first vector
                  y = t.make(false);
                  SmartPtr<DenseVector> w = t.copy(*y);
                  y->AddTwoVectors(a, *y, b, *v2, c);
                  muxocp_ipopt_AddTwoVectorsImpl(GetRawPtr(w), a, *w, b, *v2, c);
                  if (!same_vector(*y, *w)) fail("AddTwoVectors (y, y)", n, k);
               }
            }
         }
         k++;
         // fraction to the boundary: slacks x (positive, or any sign), steps d of both signs
         for (double tau : {0.99, 0.995, 1.0, 0.0}) {
            for (double xs : {1.0, -1.0}) {
               SmartPtr<DenseVector> x = t.make(h & 1), d = t.make(h & 2);
               if (xs > 0 && !x->IsHomogeneous()) {
                  for (Index i = 0; i < n; i++) x->Values()[i] = std::fabs(x->Values()[i]) + 1e-3;
               }
               const double p = x->FracToBound(*d, tau);
               const double q = muxocp_ipopt_FracToBoundImpl(GetRawPtr(x), *d, tau);
               if (!same_number(p, q)) fail("FracToBound", n, k);
               if (n > 5 && !x->IsHomogeneous() && !d->IsHomogeneous()) {
                  // all steps negative; zeros of both signs (the minimum is the last zero in
                  // Ipopt's order), then a NaN slack
                  for (Index i = 0; i < n; i++) d->Values()[i] = -std::fabs(d->Values()[i]) - 1e-3;
                  x->Values()[2] = -0.0;
                  x->Values()[5] = 0.0;
                  if (!same_number(x->FracToBound(*d, tau), muxocp_ipopt_FracToBoundImpl(GetRawPtr(x), *d, tau)))
                     fail("FracToBound (zeros)", n, k);
                  x->Values()[n / 2] = NAN;
                  if (!same_number(x->FracToBound(*d, tau), muxocp_ipopt_FracToBoundImpl(GetRawPtr(x), *d, tau)))
                     fail("FracToBound (NaN)", n, k);
               }
            }
         }
         k++;
         SmartPtr<DenseVector> m = t.make(h & 1);
         if (!same_number(m->Min(), muxocp_ipopt_MinImpl(GetRawPtr(m)))) fail("Min", n, k);
         if (n > 1 && !m->IsHomogeneous()) {
            for (Index at : {(Index)0, n - 1, n / 2}) {
               SmartPtr<DenseVector> e = t.copy(*m);
               e->Values()[at] = NAN;
               if (!same_number(e->Min(), muxocp_ipopt_MinImpl(GetRawPtr(e)))) fail("Min (NaN)", n, k);
            }
            // positive values and two zeros: +0 first in Ipopt's order, -0 in the first lane
            SmartPtr<DenseVector> e = t.copy(*m);
            for (Index i = 0; i < n; i++) e->Values()[i] = 1.0 + i;
            e->Values()[1] = 0.0;
            e->Values()[4 * (n / 8)] = -0.0;
            if (!same_number(e->Min(), muxocp_ipopt_MinImpl(GetRawPtr(e)))) fail("Min (zeros)", n, k);
         }
         k++;
         for (int div = 0; div < 2; div++) {
            SmartPtr<DenseVector> y = t.make(h & 1), x = t.make(h & 2);
            SmartPtr<DenseVector> z = t.copy(*y);
            if (div) {
               y->ElementWiseDivide(*x);
               muxocp_ipopt_ElementWiseDivideImpl(GetRawPtr(z), *x);
            } else {
               y->ElementWiseMultiply(*x);
               muxocp_ipopt_ElementWiseMultiplyImpl(GetRawPtr(z), *x);
            }
            if (!same_vector(*y, *z)) fail(div ? "ElementWiseDivide" : "ElementWiseMultiply", n, k);
         }
      }
   }
   return bad;
}

}  // namespace
