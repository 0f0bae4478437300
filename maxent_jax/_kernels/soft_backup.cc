// One soft Bellman backup on a sparse MDP, per action, and its reverse mode, each as one loop over
// the states.
//
// The backup (maxent_jax/_backup.py, plain_soft_value) is, at a non-terminal state s,
//   c_a  = sum_b p_b(a, s) v'[succ_b(a, s)]   (causal)   or   v'[succ_0(a, s)]   (ziebart2008 with
//          one successor per action: its log P is in the reward),
//   q_a  = r_a(s) + d(s) c_a,   x_a = q_a where the policy may take a (NEG when q_a <= IMPOSSIBLE),
//          -inf elsewhere,
//   v(s) = log sum_a exp(x_a),   the boundary v_T(s) at terminal states.
// MjSoftBackupValue* returns v. MjSoftBackupVjp*, given the cotangent ct of v, returns the
// cotangents of v' and r:
//   g_a(s) = pi_a(s) ct(s) [q_a > IMPOSSIBLE],   pi = softmax_a(x),   ct_r_a(s) = g_a(s),
//   ct_v'[succ_b(a, s)] += d(s) p_b(a, s) g_a(s)   (p = 1 for ziebart2008),
// with g = 0 at terminal states. XLA:CPU runs the jnp form of the reverse step as ~17 loops over
// the states; here it is one loop (gathers, softmax, g) and one scatter loop. MjSoftBackupPolicy*
// returns v with pi and log pi (soft_value_iteration's step); MjSoftBackupVjpTangent* is the
// reverse step's tangent (forward over reverse: the Hessian); MjPush* is the visitation's forward
// step. They run in chunks (of states; the tangent's of its columns) on XLA's threads. float32
// runs eight states at a time in vector registers (GCC / Clang vector extensions; GCC's
// auto-vectoriser left the plain loop scalar), with exp and log by polynomials; float64 runs the
// plain loop with std::exp / std::log.
// maxent_jax/_kernels/__init__.py builds this file; maxent_jax/_backup.py and maxent_jax/_push.py
// register it as the CPU lowering of JAX primitives whose jnp definitions are the reference.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr double kNeg = -1e30;         // maxent_jax._validation.NEG
constexpr double kImpossible = -1e24;  // maxent_jax._validation.IMPOSSIBLE

// f(c) for every chunk c in [0, n), on the calling thread and on XLA's intra-op pool. The pool
// may run a task late, on the caller's thread, or never before this returns (its contract), so
// the caller takes chunks too and waits only for chunks another thread has taken (and is
// running); a task that starts after the last chunk was taken does nothing. Which thread runs a
// chunk never changes the result: the chunks write disjoint outputs.
// `threads` caps the threads (the caller's included; 0: no cap).
template <typename F>
void parallel_chunks(ffi::ThreadPool& pool, int32_t threads, int64_t n, const F& f) {
  struct State {
    std::atomic<int64_t> next{0}, done{0};
    int64_t n = 0;
    const F* f = nullptr;
  };
  int64_t helpers = n > 1 ? std::min<int64_t>(pool.num_threads(), n - 1) : 0;
  if (threads > 0) helpers = std::min<int64_t>(helpers, threads - 1);
  if (helpers <= 0) {
    for (int64_t c = 0; c < n; ++c) f(c);
    return;
  }
  auto state = std::make_shared<State>();
  state->n = n;
  state->f = &f;
  auto work = [](State* st) {
    for (int64_t c; (c = st->next.fetch_add(1, std::memory_order_relaxed)) < st->n;) {
      (*st->f)(c);
      st->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule([state, work] { work(state.get()); });
  work(state.get());
  // Spin a few tens of microseconds (a chunk's length), then yield: a helper that the OS put on
  // this thread's core runs only when this thread lets it.
  for (int spins = 0; state->done.load(std::memory_order_acquire) < n; ++spins) {
    if (spins < 1024) {
#if defined(__x86_64__) || defined(__i386__)
      __builtin_ia32_pause();
#endif
    } else {
      std::this_thread::yield();
    }
  }
}

// Chunks of a loop over n items: at least `grain` items each (a chunk costs a task), at most 16,
// a multiple of `align` items each. Depends on n only, never on the number of threads.
inline int64_t chunk_size(int64_t n, int64_t grain, int64_t align) {
  int64_t chunks = std::max<int64_t>(1, std::min<int64_t>(16, n / grain));
  int64_t size = (n + chunks - 1) / chunks;
  return (size + align - 1) / align * align;
}

// Row indices as XLA reads and writes them (jnp's semantics, which the kernels keep for any
// index, in range or not): a negative index counts from the end (i + rows); a gather then clamps
// to [0, rows - 1], a scatter drops an update whose index is still outside [0, rows).
inline int64_t gather_row(int64_t i, int64_t rows) {
  i += i < 0 ? rows : 0;
  return i < 0 ? 0 : (i >= rows ? rows - 1 : i);
}
inline bool scatter_row(int64_t& i, int64_t rows) {
  i += i < 0 ? rows : 0;
  return i >= 0 && i < rows;
}

template <typename T>
struct Backup {
  int64_t S;          // states this backup computes (its rows of reward, succ, ...)
  int64_t R;          // rows of v_next, which succ indexes (R = S but on one shard of the states)
  int64_t G;          // columns of the values: [R] is G = 1, [R, G] a batch sharing the MDP
  const T* v_next;    // [R] or [R, G]
  const T* reward;    // [A, S]
  const T* discount;  // [1] or [S]
  const int32_t* succ;  // [B, A, S]
  const T* prob;        // [B, A, S]
  const bool* pmask;    // [A, S]
  const bool* terminal;  // [S], or [S, G] when terminal_per_column
  bool terminal_per_column;
  int B;                 // successor slots (causal; ziebart2008 takes 1)
  bool per_state_discount;
};

// The reverse step's tangent (MjSoftBackupVjpTangent*): the step's cotangent, and K tangent
// columns, each a plane of its own: dct [K, S], dv [K, R] (of v_next), dr [K, A, S] (of the
// reward); d_ct_v [K, R] and d_ct_r [K, A, S] out.
template <typename T>
struct Tangent {
  const T* ct;   // [S]
  const T* dct;  // [K, S]
  const T* dv;   // [K, R]
  const T* dr;   // [K, A, S]
  T* out_v;      // [K, R]
  T* out_r;      // [K, A, S]
};

// Chunks of states for the kernels whose chunks each write their own states: ~32,768 gathers
// per chunk (tens of microseconds; ~2048 states at A = 4, B = 4), a multiple of 8 states where
// the vectors run along them ([S] values).
template <typename T>
inline int64_t state_chunk_size(const Backup<T>& k, int a) {
  return chunk_size(k.S, std::max<int64_t>(64, 32768 / (a * k.B * k.G)), k.G == 1 ? 8 : 1);
}

// One state at a time (any T).
template <typename T>
struct Scalar {
  using V = T;
  using M = bool;
  static constexpr int kWidth = 1;
  static V load(const T* p) { return *p; }
  static V gather(const T* v, const int32_t* idx, int64_t rows) { return v[gather_row(*idx, rows)]; }
  static M mask(const bool* p) { return *p; }
  static M splat_mask(bool b) { return b; }
  static T sum(V x) { return x; }
  static M less_equal(V a, T b) { return a <= b; }
  static V select(M c, V a, V b) { return c ? a : b; }
  static M and_not(M a, M b) { return a && !b; }
  static bool any(M a) { return a; }
  static V splat(T x) { return x; }
  static V max(V a, V b) { return (a > b || a != a) ? a : b; }  // NaN in either gives NaN, as jnp.maximum
  static V exp_nonpositive(V x) { return std::exp(x); }
  static V log_total(V x) { return std::log(x); }
  static void store(T* p, V x) { *p = x; }
  static T lane(V x, int) { return x; }
};

typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
typedef unsigned char v8b __attribute__((vector_size(8)));

// Eight float32 states at a time.
struct Vec8 {
  using V = v8f;
  using M = v8i;  // lanes 0 or -1
  static constexpr int kWidth = 8;
  static V load(const float* p) {
    V x;
    __builtin_memcpy(&x, p, sizeof x);
    return x;
  }
  static V gather(const float* v, const int32_t* p, int64_t rows) {
    V x;
    for (int l = 0; l < kWidth; ++l) x[l] = v[gather_row(p[l], rows)];
    return x;
  }
  static M mask(const bool* p) {
    v8b x;
    __builtin_memcpy(&x, p, sizeof x);
    return __builtin_convertvector(x != 0, v8i);
  }
  static M splat_mask(bool b) {
    const int32_t m = b ? -1 : 0;
    return M{m, m, m, m, m, m, m, m};
  }
  static float sum(V x) { return ((x[0] + x[1]) + (x[2] + x[3])) + ((x[4] + x[5]) + (x[6] + x[7])); }
  static M less_equal(V a, float b) { return a <= b; }
  static V select(M c, V a, V b) { return c ? a : b; }
  static M and_not(M a, M b) { return a & ~b; }
  static bool any(M a) {
    bool r = false;
    for (int l = 0; l < kWidth; ++l) r |= a[l] != 0;
    return r;
  }
  static V splat(float x) { return V{x, x, x, x, x, x, x, x}; }
  static V max(V a, V b) { return ((a > b) | (a != a)) ? a : b; }  // NaN-propagating, as jnp.maximum
  // exp(x), x <= 0 or NaN (NaN stays NaN): x = n ln 2 + r, |r| <= ln 2 / 2; exp(r) by its degree-7 Taylor polynomial
  // (relative error < 2e-8), times 2^n built in the exponent bits; 0 below -87 (a softmax weight
  // under 1.6e-38 next to the max's 1, which float32 cannot tell from 0).
  static V exp_nonpositive(V x) {
    const M nan = x != x;
    const M keep = (x > -87.0f) | nan;
    x = keep ? x : splat(-87.0f);
    const V magic = splat(12582912.0f);  // 1.5 * 2^23: adding and subtracting it rounds
    // n = 0 in NaN lanes keeps the integer conversion below defined; r, p and the result are NaN.
    const V n = nan ? splat(0.0f) : (x * 1.44269504088896341f + magic) - magic;
    V r = x - n * 0.693145751953125f;  // ln 2 in two parts: n * high is exact for |n| < 2^11
    r = r - n * 1.42860682030941723212e-6f;
    V p = splat(1.0f / 5040.0f);
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const v8i bits = (__builtin_convertvector(n, v8i) + 127) << 23;
    V scale;
    __builtin_memcpy(&scale, &bits, sizeof scale);
    return keep ? p * scale : splat(0.0f);
  }
  // log(x) for x in [1, 8] (a softmax's total: the max's 1 plus at most 7 terms <= 1):
  // x = 2^k f, f in [sqrt(1/2), sqrt(2)), log f = 2 atanh(z), z = (f - 1) / (f + 1), |z| < 0.172,
  // by its series to z^9 (relative error < 4e-10); NaN stays NaN.
  static V log_total(V x) {
    const M nan = x != x;
    v8i bits;
    __builtin_memcpy(&bits, &x, sizeof bits);
    v8i k = (bits >> 23) - 127;
    const v8i mantissa = (bits & 0x007fffff) | 0x3f800000;
    V f;
    __builtin_memcpy(&f, &mantissa, sizeof f);
    const M big = f > 1.41421356f;
    f = big ? f * 0.5f : f;
    k = big ? k + 1 : k;
    const V z = (f - 1.0f) / (f + 1.0f);
    const V z2 = z * z;
    V s = splat(1.0f / 9.0f);
    s = s * z2 + 1.0f / 7.0f;
    s = s * z2 + 1.0f / 5.0f;
    s = s * z2 + 1.0f / 3.0f;
    s = s * z2 + 1.0f;
    return nan ? x : __builtin_convertvector(k, v8f) * 0.693147180559945309f + 2.0f * z * s;
  }
  static void store(float* p, V x) { __builtin_memcpy(p, &x, sizeof x); }
  static float lane(V x, int j) { return x[j]; }
};

// The softmax of a backup at Ops::kWidth lanes: q_a, exp(x_a - m) and their total, and m (and
// x_a itself where x is given). `at` reads, per action, the continuation, the reward and the
// policy mask at those lanes, and the discount: Ops::kWidth states (StatesAt), or the columns of
// one state's [S, G] values (ColumnsAt).
template <typename Ops, typename T, int A, typename At>
inline void softmax_at(const At& at, typename Ops::V* q, typename Ops::V* e, typename Ops::V& m,
                       typename Ops::V& total, typename Ops::V* x = nullptr) {
  using V = typename Ops::V;
  const V d = at.discount();
  const V neg = Ops::splat(static_cast<T>(kNeg));
  const V minus_inf = Ops::splat(-std::numeric_limits<T>::infinity());
  m = minus_inf;
  for (int a = 0; a < A; ++a) {
    q[a] = at.reward(a) + d * at.continuation(a);
    // NEG where q <= IMPOSSIBLE, q itself elsewhere: a NaN q stays NaN, as in jnp
    const V kept = Ops::select(Ops::less_equal(q[a], static_cast<T>(kImpossible)), neg, q[a]);
    e[a] = Ops::select(at.policy_mask(a), kept, minus_inf);
    m = Ops::max(m, e[a]);
  }
  total = Ops::splat(0);
  for (int a = 0; a < A; ++a) {
    if (x) x[a] = e[a];
    e[a] = Ops::exp_nonpositive(e[a] - m);
    total = total + e[a];
  }
}

// Ops::kWidth states from s, one value each: a gather per successor slot.
template <typename Ops, typename T, int A, bool kCausal>
struct StatesAt {
  using V = typename Ops::V;
  const Backup<T>& k;
  int64_t s;
  const T* v;  // the values the continuation gathers: k.v_next, or a tangent of it
  V discount() const { return k.per_state_discount ? Ops::load(k.discount + s) : Ops::splat(k.discount[0]); }
  V reward(int a) const { return Ops::load(k.reward + a * k.S + s); }
  typename Ops::M policy_mask(int a) const { return Ops::mask(k.pmask + a * k.S + s); }
  V continuation(int a) const {
    if (!kCausal) return Ops::gather(v, k.succ + a * k.S + s, k.R);
    V c = Ops::splat(0);
    for (int b = 0; b < k.B; ++b) {
      const int64_t i = (static_cast<int64_t>(b) * A + a) * k.S + s;
      c = c + Ops::load(k.prob + i) * Ops::gather(v, k.succ + i, k.R);
    }
    return c;
  }
};

// Columns [c, c + Ops::kWidth) of state s's [S, G] values: one contiguous row of each
// successor's values per load, the MDP's arrays read once for all G columns.
template <typename Ops, typename T, int A, bool kCausal>
struct ColumnsAt {
  using V = typename Ops::V;
  const Backup<T>& k;
  int64_t s, c;
  V discount() const { return Ops::splat(k.per_state_discount ? k.discount[s] : k.discount[0]); }
  V reward(int a) const { return Ops::splat(k.reward[a * k.S + s]); }
  typename Ops::M policy_mask(int a) const { return Ops::splat_mask(k.pmask[a * k.S + s]); }
  V continuation(int a) const {
    if (!kCausal) return Ops::load(k.v_next + gather_row(k.succ[a * k.S + s], k.R) * k.G + c);
    V cont = Ops::splat(0);
    for (int b = 0; b < k.B; ++b) {
      const int64_t i = (static_cast<int64_t>(b) * A + a) * k.S + s;
      cont = cont + Ops::splat(k.prob[i]) * Ops::load(k.v_next + gather_row(k.succ[i], k.R) * k.G + c);
    }
    return cont;
  }
};

template <typename Ops, typename T, int A, bool kCausal>
inline void softmax(const Backup<T>& k, int64_t s, typename Ops::V* q, typename Ops::V* e,
                    typename Ops::V& m, typename Ops::V& total, typename Ops::V* x = nullptr) {
  softmax_at<Ops, T, A>(StatesAt<Ops, T, A, kCausal>{k, s, k.v_next}, q, e, m, total, x);
}

template <typename Ops, typename T, int A, bool kCausal>
inline void softmax_columns(const Backup<T>& k, int64_t s, int64_t c, typename Ops::V* q,
                            typename Ops::V* e, typename Ops::V& m, typename Ops::V& total) {
  softmax_at<Ops, T, A>(ColumnsAt<Ops, T, A, kCausal>{k, s, c}, q, e, m, total);
}

template <typename Ops, typename T>
inline typename Ops::M terminal_columns(const Backup<T>& k, int64_t s, int64_t c) {
  return k.terminal_per_column ? Ops::mask(k.terminal + s * k.G + c) : Ops::splat_mask(k.terminal[s]);
}

template <typename T>
using Fast = std::conditional_t<std::is_same_v<T, float>, Vec8, Scalar<T>>;

template <typename T, int A, bool kCausal>
struct Kernels {
  template <typename Ops>
  static void value_at(const Backup<T>& k, const T* v_terminal, int64_t s, T* v) {
    typename Ops::V q[A], e[A], m, total;
    softmax<Ops, T, A, kCausal>(k, s, q, e, m, total);
    Ops::store(v + s, Ops::select(Ops::mask(k.terminal + s), Ops::load(v_terminal + s),
                                  m + Ops::log_total(total)));
  }

  // States [lo, hi) (lo a multiple of the vector width).
  static void value(const Backup<T>& k, const T* v_terminal, int64_t lo, int64_t hi, T* v) {
    using Ops = Fast<T>;
    const int64_t full = lo + (hi - lo) - (hi - lo) % Ops::kWidth;
    for (int64_t s = lo; s < full; s += Ops::kWidth) value_at<Ops>(k, v_terminal, s, v);
    for (int64_t s = full; s < hi; ++s) value_at<Scalar<T>>(k, v_terminal, s, v);
  }

  // V, pi and log pi at Ops::kWidth states from s, as planning.soft_backup computes them:
  // uniform over the policy's actions at terminal states, 0 (log: NEG) off them and at dead ends.
  // pi or log_pi null: not computed (soft_policy's outputs that a program does not use).
  template <typename Ops>
  static void policy_at(const Backup<T>& k, const T* v_terminal, const bool* dead_end, int64_t s,
                        T* v, T* pi, T* log_pi) {
    using V = typename Ops::V;
    using M = typename Ops::M;
    V q[A], x[A], e[A], m, total;
    softmax<Ops, T, A, kCausal>(k, s, q, e, m, total, x);
    const int64_t S = k.S;
    const M terminal = Ops::mask(k.terminal + s);
    const V zero = Ops::splat(0), one = Ops::splat(1);
    const V log_total = Ops::log_total(total);
    Ops::store(v + s, Ops::select(terminal, Ops::load(v_terminal + s), m + log_total));
    if (!pi && !log_pi) return;
    const M dead = Ops::mask(dead_end + s);
    M pm[A];
    for (int a = 0; a < A; ++a) pm[a] = Ops::mask(k.pmask + a * S + s);
    // the uniform policy of terminal states, where any of these lanes is one (every state keeps
    // one policy action: n_valid >= 1; maxent_jax.mdp.Planes.policy_mask)
    V uniform = zero, log_uniform = zero;
    if (Ops::any(terminal)) {
      V n_valid = zero;
      for (int a = 0; a < A; ++a) n_valid = n_valid + Ops::select(pm[a], one, zero);
      uniform = one / n_valid;
      log_uniform = zero - Ops::log_total(n_valid);
    }
    const V inv_total = one / total;  // one division for the A probabilities
    const V neg = Ops::splat(static_cast<T>(kNeg));
    for (int a = 0; a < A; ++a) {
      const M live = Ops::and_not(pm[a], dead);
      if (pi) {
        const V p = Ops::select(terminal, Ops::select(pm[a], uniform, zero), e[a] * inv_total);
        Ops::store(pi + a * S + s, Ops::select(live, p, zero));
      }
      if (log_pi) {
        const V lp = Ops::select(terminal, log_uniform, (x[a] - m) - log_total);
        Ops::store(log_pi + a * S + s, Ops::select(live, lp, neg));
      }
    }
  }

  // States [lo, hi) (lo a multiple of the vector width).
  static void policy(const Backup<T>& k, const T* v_terminal, const bool* dead_end, int64_t lo,
                     int64_t hi, T* v, T* pi, T* log_pi) {
    using Ops = Fast<T>;
    const int64_t full = lo + (hi - lo) - (hi - lo) % Ops::kWidth;
    for (int64_t s = lo; s < full; s += Ops::kWidth) policy_at<Ops>(k, v_terminal, dead_end, s, v, pi, log_pi);
    for (int64_t s = full; s < hi; ++s) policy_at<Scalar<T>>(k, v_terminal, dead_end, s, v, pi, log_pi);
  }

  template <typename Ops>
  static void weights_at(const Backup<T>& k, const T* ct, int64_t s, T* ct_r) {
    using V = typename Ops::V;
    V q[A], e[A], m, total;
    softmax<Ops, T, A, kCausal>(k, s, q, e, m, total);
    const V zero = Ops::splat(0);
    const V scale = Ops::select(Ops::mask(k.terminal + s), zero, Ops::load(ct + s) / total);
    for (int a = 0; a < A; ++a)
      Ops::store(ct_r + a * k.S + s,
                 Ops::select(Ops::less_equal(q[a], static_cast<T>(kImpossible)), zero, e[a] * scale));
  }

  // States [lo, hi) (lo a multiple of the vector width): their weights into ct_r, scattered
  // into ct_v (zeroed by the caller).
  static void vjp(const Backup<T>& k, const T* ct, int64_t lo, int64_t hi, T* ct_v, T* ct_r) {
    using Ops = Fast<T>;
    const int64_t S = k.S, full = lo + (hi - lo) - (hi - lo) % Ops::kWidth;
    for (int64_t s = lo; s < full; s += Ops::kWidth) weights_at<Ops>(k, ct, s, ct_r);
    for (int64_t s = full; s < hi; ++s) weights_at<Scalar<T>>(k, ct, s, ct_r);
    for (int a = 0; a < A; ++a) {
      const T* g = ct_r + a * S;
      for (int b = 0; b < (kCausal ? k.B : 1); ++b) {
        const int64_t off = (static_cast<int64_t>(b) * A + a) * S;
        const int32_t* to = k.succ + off;
        const T* p = k.prob + off;
        for (int64_t s = lo; s < hi; ++s) {
          const T d = k.per_state_discount ? k.discount[s] : k.discount[0];
          int64_t r = to[s];
          if (scatter_row(r, k.R)) ct_v[r] += d * (kCausal ? p[s] : T(1)) * g[s];
        }
      }
    }
  }

  // [S, G] values: states one by one, each state's G columns eight at a time.
  template <typename Ops>
  static void value_columns_at(const Backup<T>& k, const T* v_terminal, int64_t s, int64_t c, T* v) {
    typename Ops::V q[A], e[A], m, total;
    softmax_columns<Ops, T, A, kCausal>(k, s, c, q, e, m, total);
    const int64_t i = s * k.G + c;
    Ops::store(v + i, Ops::select(terminal_columns<Ops>(k, s, c), Ops::load(v_terminal + i),
                                  m + Ops::log_total(total)));
  }

  static void value_columns(const Backup<T>& k, const T* v_terminal, int64_t lo, int64_t hi, T* v) {
    using Ops = Fast<T>;
    const int64_t full = k.G - k.G % Ops::kWidth;
    for (int64_t s = lo; s < hi; ++s) {
      for (int64_t c = 0; c < full; c += Ops::kWidth) value_columns_at<Ops>(k, v_terminal, s, c, v);
      for (int64_t c = full; c < k.G; ++c) value_columns_at<Scalar<T>>(k, v_terminal, s, c, v);
    }
  }

  // g at columns [c, c + width) of state s, added to ct_r_s[a] (summed over the columns: the
  // reward is shared) and scattered to the successors' rows of ct_v.
  template <typename Ops>
  static void vjp_columns_at(const Backup<T>& k, const T* ct, int64_t s, int64_t c, T* ct_v, T* ct_r_s) {
    using V = typename Ops::V;
    V q[A], e[A], m, total;
    softmax_columns<Ops, T, A, kCausal>(k, s, c, q, e, m, total);
    const int64_t S = k.S, G = k.G;
    const V zero = Ops::splat(0);
    const V scale = Ops::select(terminal_columns<Ops>(k, s, c), zero, Ops::load(ct + s * G + c) / total);
    const T d = k.per_state_discount ? k.discount[s] : k.discount[0];
    for (int a = 0; a < A; ++a) {
      const V g = Ops::select(Ops::less_equal(q[a], static_cast<T>(kImpossible)), zero, e[a] * scale);
      ct_r_s[a] += Ops::sum(g);
      for (int b = 0; b < (kCausal ? k.B : 1); ++b) {
        const int64_t i = (static_cast<int64_t>(b) * A + a) * S + s;
        int64_t r = k.succ[i];
        if (!scatter_row(r, k.R)) continue;
        T* row = ct_v + r * G + c;
        Ops::store(row, Ops::load(row) + g * Ops::splat(d * (kCausal ? k.prob[i] : T(1))));
      }
    }
  }

  static void vjp_columns(const Backup<T>& k, const T* ct, int64_t lo, int64_t hi, T* ct_v, T* ct_r) {
    using Ops = Fast<T>;
    const int64_t S = k.S, G = k.G, full = G - G % Ops::kWidth;
    for (int64_t s = lo; s < hi; ++s) {
      T ct_r_s[A] = {};
      for (int64_t c = 0; c < full; c += Ops::kWidth) vjp_columns_at<Ops>(k, ct, s, c, ct_v, ct_r_s);
      for (int64_t c = full; c < G; ++c) vjp_columns_at<Scalar<T>>(k, ct, s, c, ct_v, ct_r_s);
      for (int a = 0; a < A; ++a) ct_r[a * S + s] = ct_r_s[a];
    }
  }

  // The tangent of the reverse step at Ops::kWidth states from s, for tangent columns [k0, k1):
  // the softmax once, then per column dq_a = [live] (dr_a + d dc_a) (dc_a: the continuation of
  // dv'), dV = sum_a pi_a dq_a and dg_a = [live] pi_a (dct + ct (dq_a - dV)), ct and dct 0 at
  // terminal states, into d_ct_r; live: the policy's action with q_a above IMPOSSIBLE.
  template <typename Ops>
  static void tangent_at(const Backup<T>& k, const Tangent<T>& t, int64_t s, int64_t k0, int64_t k1) {
    using V = typename Ops::V;
    using M = typename Ops::M;
    V q[A], e[A], m, total, pi[A];
    M live[A];
    softmax<Ops, T, A, kCausal>(k, s, q, e, m, total);
    const int64_t S = k.S;
    const V zero = Ops::splat(0);
    for (int a = 0; a < A; ++a) {
      live[a] = Ops::and_not(Ops::mask(k.pmask + a * S + s), Ops::less_equal(q[a], static_cast<T>(kImpossible)));
      pi[a] = e[a] / total;
    }
    const M terminal = Ops::mask(k.terminal + s);
    const V g = Ops::select(terminal, zero, Ops::load(t.ct + s));
    const V d = k.per_state_discount ? Ops::load(k.discount + s) : Ops::splat(k.discount[0]);
    for (int64_t c = k0; c < k1; ++c) {
      const StatesAt<Ops, T, A, kCausal> at{k, s, t.dv + c * k.R};
      const T* dr = t.dr + c * A * S;
      V dq[A];
      for (int a = 0; a < A; ++a) dq[a] = Ops::select(live[a], Ops::load(dr + a * S + s) + d * at.continuation(a), zero);
      V dv = pi[0] * dq[0];
      for (int a = 1; a < A; ++a) dv = dv + pi[a] * dq[a];
      const V dg0 = Ops::select(terminal, zero, Ops::load(t.dct + c * S + s));
      T* out_r = t.out_r + c * A * S;
      for (int a = 0; a < A; ++a) Ops::store(out_r + a * S + s, Ops::select(live[a], pi[a] * (dg0 + g * (dq[a] - dv)), zero));
    }
  }

  // Columns [k0, k1) of one element's tangent: every state's dg into d_ct_r, then d dg pushed
  // along the successors into d_ct_v (zeroed here), p_b (d dg_a) into row succ_b(a, s), in the
  // order (b, a, s) of the push kernel.
  static void tangent(const Backup<T>& k, const Tangent<T>& t, int64_t k0, int64_t k1) {
    using Ops = Fast<T>;
    const int64_t S = k.S, full = S - S % Ops::kWidth;
    for (int64_t s = 0; s < full; s += Ops::kWidth) tangent_at<Ops>(k, t, s, k0, k1);
    for (int64_t s = full; s < S; ++s) tangent_at<Scalar<T>>(k, t, s, k0, k1);
    for (int64_t c = k0; c < k1; ++c) {
      T* out_v = t.out_v + c * k.R;
      for (int64_t r = 0; r < k.R; ++r) out_v[r] = 0;
      for (int b = 0; b < (kCausal ? k.B : 1); ++b) {
        for (int a = 0; a < A; ++a) {
          const int64_t off = (static_cast<int64_t>(b) * A + a) * S;
          const T* dg = t.out_r + c * A * S + a * S;
          for (int64_t s = 0; s < S; ++s) {
            const T d = k.per_state_discount ? k.discount[s] : k.discount[0];
            int64_t r = k.succ[off + s];
            if (scatter_row(r, k.R)) out_v[r] += (kCausal ? k.prob[off + s] : T(1)) * (dg[s] * d);
          }
        }
      }
    }
  }
};

// Runs f.template run<Kernels<T, A, causal>>() for the runtime A <= 8.
template <typename T, int A, typename F>
bool dispatch(int a, bool causal, F& f) {
  if (a == A) {
    if (causal) f.template run<Kernels<T, A, true>>();
    else f.template run<Kernels<T, A, false>>();
    return true;
  }
  if constexpr (A < 8) return dispatch<T, A + 1>(a, causal, f);
  return false;
}

// The two kernels as callables of the Kernels instance that dispatch picks.
template <typename T>
struct RunValue {
  const Backup<T>& k;
  const T* v_terminal;
  int64_t lo, hi;
  T* v;
  template <typename K>
  void run() {
    if (k.G == 1) K::value(k, v_terminal, lo, hi, v);
    else K::value_columns(k, v_terminal, lo, hi, v);
  }
};

template <typename T>
struct RunVjp {
  const Backup<T>& k;
  const T* ct;
  int64_t lo, hi;
  T* ct_v;
  T* ct_r;
  template <typename K>
  void run() {
    if (k.G == 1) K::vjp(k, ct, lo, hi, ct_v, ct_r);
    else K::vjp_columns(k, ct, lo, hi, ct_v, ct_r);
  }
};

template <typename T>
struct RunTangent {
  const Backup<T>& k;
  const Tangent<T>& t;
  int64_t k0, k1;
  template <typename K>
  void run() {
    K::tangent(k, t, k0, k1);
  }
};

template <typename T>
struct RunPolicy {
  const Backup<T>& k;
  const T* v_terminal;
  const bool* dead_end;
  int64_t lo, hi;
  T* v;
  T* pi;
  T* log_pi;
  template <typename K>
  void run() {
    K::policy(k, v_terminal, dead_end, lo, hi, v, pi, log_pi);
  }
};

// A kernel call may carry a batch: operand i has a leading axis of N when bit i of the
// `batched` attribute is set (the primitive's batching rule puts a vmapped operand's batch
// there), and is shared by the N elements otherwise; the outputs then have a leading axis of N.
// Each element is computed as the unbatched kernel computes it, so a batch equals a loop of
// single calls bit for bit.
inline bool bit(int32_t mask, int i) { return (mask >> i) & 1; }

// The dimensions of one batch element of a buffer.
template <typename Buf>
ffi::Span<const int64_t> element_dims(const Buf& b, bool batched) {
  auto d = b.dimensions();
  return batched ? d.last(d.size() - 1) : d;
}

inline int64_t product(ffi::Span<const int64_t> d) {
  int64_t n = 1;
  for (int64_t x : d) n *= x;
  return n;
}

// N from the batched operands' leading axes (1 when none is batched): -1 when they disagree or
// a batched operand has no leading axis.
template <typename... Bufs>
int64_t batch_size(int32_t mask, const Bufs&... bufs) {
  int64_t n = -1, i = 0;
  bool ok = true;
  auto one = [&](const auto& b) {
    if (bit(mask, static_cast<int>(i++))) {
      auto d = b.dimensions();
      if (d.size() == 0 || (n >= 0 && d[0] != n)) ok = false;
      else n = d[0];
    }
  };
  (one(bufs), ...);
  return ok ? (n < 0 ? 1 : n) : -1;
}

// One backup's operands for every batch element: element m's pointers are base's plus m times
// each operand's stride (0 for a shared operand).
template <typename T>
struct BatchedBackup {
  Backup<T> base;
  int64_t N = 1;
  int64_t sv = 0, sr = 0, sd = 0, ss = 0, sp = 0, sm = 0, st = 0;
  Backup<T> at(int64_t m) const {
    Backup<T> k = base;
    k.v_next += m * sv;
    k.reward += m * sr;
    k.discount += m * sd;
    k.succ += m * ss;
    k.prob += m * sp;
    k.pmask += m * sm;
    k.terminal += m * st;
    return k;
  }
};

// `pos`: the operand positions of v_next, reward, discount, succ, prob, pmask and terminal in
// the kernel's operands (their bits of `batched`); `n`: the batch size.
template <ffi::DataType DT>
ffi::Error make_backup(ffi::Buffer<DT>& v_next, ffi::Buffer<DT>& reward, ffi::Buffer<DT>& discount,
                       ffi::Buffer<ffi::S32>& succ, ffi::Buffer<DT>& prob,
                       ffi::Buffer<ffi::PRED>& pmask, ffi::Buffer<ffi::PRED>& terminal,
                       int32_t causal, int32_t batched, const int (&pos)[7], int64_t n,
                       BatchedBackup<ffi::NativeType<DT>>* out, int* a) {
  auto sd = element_dims(succ, bit(batched, pos[3]));
  if (sd.size() != 3) return ffi::Error::InvalidArgument("successors must be [B, A, S]");
  const int b = static_cast<int>(sd[0]);
  *a = static_cast<int>(sd[1]);
  const int64_t S = sd[2];
  auto vd = element_dims(v_next, bit(batched, pos[0]));
  if (vd.size() < 1 || vd.size() > 2) return ffi::Error::InvalidArgument("soft backup kernel: v_next must be [R] or [R, G]");
  const int64_t R = vd[0], G = vd.size() == 2 ? vd[1] : 1;
  const int64_t nd = product(element_dims(discount, bit(batched, pos[2])));
  const int64_t nt = product(element_dims(terminal, bit(batched, pos[6])));
  if (R < 1 || product(element_dims(reward, bit(batched, pos[1]))) != *a * S ||
      product(element_dims(pmask, bit(batched, pos[5]))) != *a * S || (nt != S && nt != S * G) ||
      product(element_dims(prob, bit(batched, pos[4]))) != product(sd) || (nd != 1 && nd != S))
    return ffi::Error::InvalidArgument("soft backup kernel: inconsistent shapes");
  if (!causal && b != 1) return ffi::Error::InvalidArgument("ziebart2008 takes one successor");
  if (*a < 1 || *a > 8 || b < 1 || b > 16)
    return ffi::Error::InvalidArgument("soft backup kernel: 1-8 actions, 1-16 successors");
  out->base = Backup<ffi::NativeType<DT>>{S, R, G, v_next.typed_data(), reward.typed_data(),
                                          discount.typed_data(), succ.typed_data(), prob.typed_data(),
                                          pmask.typed_data(), terminal.typed_data(), G > 1 && nt == S * G,
                                          b, nd == S};
  out->N = n;
  auto stride = [&](int p, int64_t size) { return bit(batched, p) ? size : int64_t{0}; };
  out->sv = stride(pos[0], R * G);
  out->sr = stride(pos[1], *a * S);
  out->sd = stride(pos[2], nd);
  out->ss = stride(pos[3], product(sd));
  out->sp = stride(pos[4], product(sd));
  out->sm = stride(pos[5], *a * S);
  out->st = stride(pos[6], nt);
  return ffi::Error::Success();
}

// V_t [S] or [S, G] from V_{t+1} (the likelihood's step), the states of every batch element in
// chunks on XLA's threads: each chunk writes its own states' values, so the result does not
// depend on the threads.
template <ffi::DataType DT>
ffi::Error ValueImpl(ffi::ThreadPool pool, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                     ffi::Buffer<DT> discount, ffi::Buffer<DT> v_terminal, ffi::Buffer<ffi::S32> succ,
                     ffi::Buffer<DT> prob, ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal,
                     int32_t causal, int32_t threads, int32_t batched, ffi::ResultBuffer<DT> v) {
  using T = ffi::NativeType<DT>;
  const int64_t n = batch_size(batched, v_next, reward, discount, v_terminal, succ, prob, pmask, terminal);
  if (n < 0) return ffi::Error::InvalidArgument("soft backup kernel: inconsistent batch axes");
  BatchedBackup<T> bk;
  int a;
  static constexpr int kPos[7] = {0, 1, 2, 4, 5, 6, 7};
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, batched, kPos, n, &bk, &a);
  if (err.failure()) return err;
  const Backup<T>& k0 = bk.base;
  const int64_t per = k0.S * k0.G;
  if (product(element_dims(v_terminal, bit(batched, 3))) != per ||
      static_cast<int64_t>(v->element_count()) != n * per)
    return ffi::Error::InvalidArgument("soft backup kernel: v_terminal and V must be [S] or [S, G]");
  const int64_t svt = bit(batched, 3) ? per : 0;
  const int64_t size = state_chunk_size(k0, a);
  const int64_t chunks = (k0.S + size - 1) / size;
  const T* vt = v_terminal.typed_data();
  T* out = v->typed_data();
  parallel_chunks(pool, threads, n * chunks, [&](int64_t c) {
    const int64_t m = c / chunks, j = c % chunks;
    const Backup<T> k = bk.at(m);
    RunValue<T> f{k, vt + m * svt, j * size, std::min(k.S, (j + 1) * size), out + m * per};
    dispatch<T, 1>(a, causal != 0, f);
  });
  return ffi::Error::Success();
}

// One element's reverse step: its states in one chunk, or (split) in two, the second scattering
// into `part`, which is then added to ct_v; ct_v [R, G] and ct_r [A, S] are written whole.
template <typename T>
void vjp_one(ffi::ThreadPool* pool, int32_t threads, const Backup<T>& k, int a, bool causal, const T* ct,
             bool split, T* part, T* out_v, T* out_r) {
  const int64_t n = k.R * k.G;
  const int64_t chunks = split ? 2 : 1;
  const int64_t size = chunks == 1 ? k.S : ((k.S + 1) / 2 + 7) / 8 * 8;  // a multiple of 8
  auto chunk = [&](int64_t c) {
    T* dst = c == 0 ? out_v : part;
    for (int64_t i = 0; i < n; ++i) dst[i] = 0;
    RunVjp<T> f{k, ct, std::min(k.S, c * size), std::min(k.S, (c + 1) * size), dst, out_r};
    dispatch<T, 1>(a, causal, f);
  };
  if (pool) parallel_chunks(*pool, threads, chunks, chunk);
  else for (int64_t c = 0; c < chunks; ++c) chunk(c);
  if (split) {
    const int64_t rows = chunk_size(n, 65536, 8);
    auto add = [&](int64_t c) {
      for (int64_t i = c * rows, end = std::min(n, (c + 1) * rows); i < end; ++i) out_v[i] += part[i];
    };
    if (pool) parallel_chunks(*pool, threads, (n + rows - 1) / rows, add);
    else for (int64_t c = 0; c < (n + rows - 1) / rows; ++c) add(c);
  }
}

// The cotangents of V_{t+1} and of the reward from that of V_t (the likelihood's reverse step).
// `split`: the states in two chunks, the second scattering into a scratch copy of ct_v that is
// then added to it. Unbatched, the two chunks run on XLA's threads with the scratch buffer the
// lowering passes (shaped as v_next); in a batch, the elements run on the threads, each split
// as an unbatched call would be, into scratch of its own (the lowering's buffer is then [0]).
// Which thread runs a chunk never changes the result.
template <ffi::DataType DT>
ffi::Error VjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> ct, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                   ffi::Buffer<DT> discount, ffi::Buffer<ffi::S32> succ, ffi::Buffer<DT> prob,
                   ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal, int32_t causal,
                   int32_t threads, int32_t batched, int32_t split, ffi::ResultBuffer<DT> ct_v,
                   ffi::ResultBuffer<DT> ct_r, ffi::ResultBuffer<DT> scratch) {
  using T = ffi::NativeType<DT>;
  const int64_t n = batch_size(batched, ct, v_next, reward, discount, succ, prob, pmask, terminal);
  if (n < 0) return ffi::Error::InvalidArgument("soft backup kernel: inconsistent batch axes");
  BatchedBackup<T> bk;
  int a;
  static constexpr int kPos[7] = {1, 2, 3, 4, 5, 6, 7};
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, batched, kPos, n, &bk, &a);
  if (err.failure()) return err;
  const Backup<T>& k0 = bk.base;
  const int64_t rows = k0.R * k0.G, per = k0.S * k0.G, n_scratch = static_cast<int64_t>(scratch->element_count());
  if (product(element_dims(ct, bit(batched, 0))) != per || static_cast<int64_t>(ct_v->element_count()) != n * rows ||
      static_cast<int64_t>(ct_r->element_count()) != n * a * k0.S ||
      n_scratch != (split && batched == 0 ? rows : 0))
    return ffi::Error::InvalidArgument("soft backup kernel: ct [S, ...], ct_v as v_next, ct_r [A, S], scratch");
  const int64_t sct = bit(batched, 0) ? per : 0;
  T* out_v = ct_v->typed_data();
  T* out_r = ct_r->typed_data();
  if (batched == 0) {
    vjp_one(&pool, threads, k0, a, causal != 0, ct.typed_data(), split != 0, split ? scratch->typed_data() : nullptr,
            out_v, out_r);
    return ffi::Error::Success();
  }
  parallel_chunks(pool, threads, n, [&](int64_t m) {
    std::vector<T> part(split ? rows : 0);
    vjp_one<T>(nullptr, 1, bk.at(m), a, causal != 0, ct.typed_data() + m * sct, split != 0, part.data(),
               out_v + m * rows, out_r + m * a * k0.S);
  });
  return ffi::Error::Success();
}

// The tangent of the reverse step (maxent_jax/_backup.py, backup_vjp_tangent: the step of
// forward-over-reverse, hessian's) in its cotangent, V_{t+1} and the reward, for K tangent
// columns per batch element sharing the element's primal step ([S] values only). The elements
// and groups of columns run on XLA's threads; each column is computed as it would be alone (its
// softmax recomputed per group), so the result does not depend on the threads.
template <ffi::DataType DT>
ffi::Error TangentImpl(ffi::ThreadPool pool, ffi::Buffer<DT> ct, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                       ffi::Buffer<DT> discount, ffi::Buffer<ffi::S32> succ, ffi::Buffer<DT> prob,
                       ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal, ffi::Buffer<DT> dct,
                       ffi::Buffer<DT> dv_next, ffi::Buffer<DT> dreward, int32_t causal, int32_t threads,
                       int32_t batched, ffi::ResultBuffer<DT> d_ct_v, ffi::ResultBuffer<DT> d_ct_r) {
  using T = ffi::NativeType<DT>;
  const int64_t n =
      batch_size(batched, ct, v_next, reward, discount, succ, prob, pmask, terminal, dct, dv_next, dreward);
  if (n < 0) return ffi::Error::InvalidArgument("soft backup tangent kernel: inconsistent batch axes");
  BatchedBackup<T> bk;
  int a;
  static constexpr int kPos[7] = {1, 2, 3, 4, 5, 6, 7};
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, batched, kPos, n, &bk, &a);
  if (err.failure()) return err;
  const Backup<T>& k0 = bk.base;
  const int64_t S = k0.S, R = k0.R, AS = a * S;
  // an empty batch, no states or no tangent columns (jacfwd of zero weights): nothing to write
  if (n == 0 || S == 0 || dct.element_count() == 0) {
    if (d_ct_v->element_count() == 0 && d_ct_r->element_count() == 0) return ffi::Error::Success();
    return ffi::Error::InvalidArgument("soft backup tangent kernel: empty tangents with non-empty outputs");
  }
  const int64_t K = product(element_dims(dct, bit(batched, 8))) / S;
  if (k0.G != 1 || K < 1 || product(element_dims(ct, bit(batched, 0))) != S ||
      product(element_dims(dct, bit(batched, 8))) != K * S || product(element_dims(dv_next, bit(batched, 9))) != K * R ||
      product(element_dims(dreward, bit(batched, 10))) != K * AS ||
      static_cast<int64_t>(d_ct_v->element_count()) != n * K * R ||
      static_cast<int64_t>(d_ct_r->element_count()) != n * K * AS)
    return ffi::Error::InvalidArgument(
        "soft backup tangent kernel: ct [S], v_next [R], dct [K, S], dv [K, R], dr [K, A, S] per element");
  auto stride = [&](int i, int64_t size) { return bit(batched, i) ? size : int64_t{0}; };
  const int64_t sct = stride(0, S), sdct = stride(8, K * S), sdv = stride(9, K * R), sdr = stride(10, K * AS);
  // groups of columns: enough tasks for the threads where the batch is smaller than their count,
  // from as much work on as the reverse step splits its states at (a task handed to a busy pool
  // thread costs more than a small step: the suite's small Hessians took ~15 % more CPU)
  int64_t workers = static_cast<int64_t>(pool.num_threads()) + 1;
  if (threads > 0) workers = std::min<int64_t>(workers, threads);
  const int64_t updates = S * K * a * (causal ? k0.B : 1);
  const bool split = S * K >= 16384 && updates >= 65536;
  const int64_t groups = split ? std::min<int64_t>(K, std::max<int64_t>(1, (workers + n - 1) / n)) : 1;
  const int64_t per_group = (K + groups - 1) / groups;
  parallel_chunks(pool, threads, n * groups, [&](int64_t c) {
    const int64_t m = c / groups, j = c % groups;
    const int64_t lo = std::min(K, j * per_group), hi = std::min(K, (j + 1) * per_group);
    if (lo >= hi) return;
    const Backup<T> k = bk.at(m);
    const Tangent<T> t{ct.typed_data() + m * sct, dct.typed_data() + m * sdct, dv_next.typed_data() + m * sdv,
                       dreward.typed_data() + m * sdr, d_ct_v->typed_data() + m * K * R,
                       d_ct_r->typed_data() + m * K * AS};
    RunTangent<T> f{k, t, lo, hi};
    dispatch<T, 1>(a, causal != 0, f);
  });
  return ffi::Error::Success();
}

// dst[to[j]] += p[j] x[j] for j in [j0, j1), in that order (an index outside [0, rows) after
// counting a negative one from the end adds nothing, as XLA's scatter drops it); float32 forms
// eight products at a time in a vector register (the scalar loop, which GCC left scalar, took
// ~30 % longer).
template <typename T>
inline void push_row(const T* p, const int32_t* to, const T* x, int64_t j0, int64_t j1, int64_t rows, T* dst) {
  int64_t j = j0;
  if constexpr (std::is_same_v<T, float>) {
    for (; j + Vec8::kWidth <= j1; j += Vec8::kWidth) {
      const v8f u = Vec8::load(p + j) * Vec8::load(x + j);
      for (int l = 0; l < Vec8::kWidth; ++l) {
        int64_t r = to[j + l];
        if (scatter_row(r, rows)) dst[r] += u[l];
      }
    }
  }
  for (; j < j1; ++j) {
    const T u = p[j] * x[j];
    int64_t r = to[j];
    if (scatter_row(r, rows)) dst[r] += u;
  }
}

// V_t, pi_t and log pi_t [A, S] from V_{t+1} [R] (maxent_jax/_backup.py, soft_policy: the step of
// soft_value_iteration's backward pass), the states of every batch element in chunks on XLA's
// threads.
template <ffi::DataType DT>
ffi::Error PolicyImpl(ffi::ThreadPool pool, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                      ffi::Buffer<DT> discount, ffi::Buffer<DT> v_terminal, ffi::Buffer<ffi::S32> succ,
                      ffi::Buffer<DT> prob, ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal,
                      ffi::Buffer<ffi::PRED> dead_end, int32_t causal, int32_t threads, int32_t batched,
                      ffi::ResultBuffer<DT> v, ffi::ResultBuffer<DT> pi, ffi::ResultBuffer<DT> log_pi) {
  using T = ffi::NativeType<DT>;
  const int64_t n = batch_size(batched, v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end);
  if (n < 0) return ffi::Error::InvalidArgument("soft policy kernel: inconsistent batch axes");
  BatchedBackup<T> bk;
  int a;
  static constexpr int kPos[7] = {0, 1, 2, 4, 5, 6, 7};
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, batched, kPos, n, &bk, &a);
  if (err.failure()) return err;
  const Backup<T>& k0 = bk.base;
  const int64_t S = k0.S, AS = a * S;
  // pi or log pi shaped [0]: an output the program does not use, not computed
  const int64_t n_pi = static_cast<int64_t>(pi->element_count());
  const int64_t n_log_pi = static_cast<int64_t>(log_pi->element_count());
  if (k0.G != 1 || product(element_dims(v_terminal, bit(batched, 3))) != S ||
      product(element_dims(dead_end, bit(batched, 8))) != S || static_cast<int64_t>(v->element_count()) != n * S ||
      (n_pi != 0 && n_pi != n * AS) || (n_log_pi != 0 && n_log_pi != n * AS))
    return ffi::Error::InvalidArgument("soft policy kernel: v_terminal, dead_end, V [S]; pi, log pi [A, S] or [0]");
  const int64_t svt = bit(batched, 3) ? S : 0, sde = bit(batched, 8) ? S : 0;
  const int64_t size = state_chunk_size(k0, a);
  const int64_t chunks = (S + size - 1) / size;
  const T* vt = v_terminal.typed_data();
  const bool* dead = dead_end.typed_data();
  T* out_v = v->typed_data();
  T* out_pi = n_pi ? pi->typed_data() : nullptr;
  T* out_log_pi = n_log_pi ? log_pi->typed_data() : nullptr;
  parallel_chunks(pool, threads, n * chunks, [&](int64_t c) {
    const int64_t m = c / chunks, j = c % chunks;
    RunPolicy<T> f{bk.at(m), vt + m * svt, dead + m * sde, j * size, std::min(S, (j + 1) * size), out_v + m * S,
                   out_pi ? out_pi + m * AS : nullptr, out_log_pi ? out_log_pi + m * AS : nullptr};
    dispatch<T, 1>(a, causal != 0, f);
  });
  return ffi::Error::Success();
}

// One element's forward step: out[succ_b(a, s)] += p_b(a, s) x(a, s) over all (b, a, s), in
// that order (XLA's scatter's), in chunks of that order: each chunk adds into its own [R] (the
// first into out), and the chunks' sums are added in their order, so the result does not depend
// on the threads (pool: the chunks on XLA's threads; null: one after another).
template <typename T>
void push_one(ffi::ThreadPool* pool, int32_t threads, const T* xs, const T* p, const int32_t* to, int64_t B,
              int64_t AS, int64_t R, T* o) {
  // a chunk's own [R] costs R writes and R adds: chunks of at least 8 R updates
  const int64_t N = B * AS, size = chunk_size(N, std::max<int64_t>(32768, 8 * R), 1);
  const int64_t chunks = (N + size - 1) / size;
  std::vector<T> partial((chunks - 1) * R);
  auto chunk = [&](int64_t c) {
    T* dst = c == 0 ? o : partial.data() + (c - 1) * R;
    for (int64_t s = 0; s < R; ++s) dst[s] = 0;
    const int64_t lo = c * size, hi = std::min(N, lo + size);
    for (int64_t b = lo / AS; b < B && b * AS < hi; ++b) {
      const int64_t j0 = std::max<int64_t>(lo - b * AS, 0), j1 = std::min(hi - b * AS, AS);
      push_row(p + b * AS, to + b * AS, xs, j0, j1, R, dst);
    }
  };
  if (pool) parallel_chunks(*pool, threads, chunks, chunk);
  else for (int64_t c = 0; c < chunks; ++c) chunk(c);
  for (int64_t c = 1; c < chunks; ++c) {
    const T* src = partial.data() + (c - 1) * R;
    for (int64_t s = 0; s < R; ++s) o[s] += src[s];
  }
}

// The sparse forward step of the visitation (maxent_jax/_push.py, push_rows): x [A, S] pushed
// along prob / succ [B, A, S] into out [R]; in a batch, the elements run on XLA's threads.
template <ffi::DataType DT>
ffi::Error PushImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> prob, ffi::Buffer<ffi::S32> succ,
                    int32_t threads, int32_t batched, ffi::ResultBuffer<DT> out) {
  using T = ffi::NativeType<DT>;
  const int64_t n = batch_size(batched, x, prob, succ);
  if (n < 0) return ffi::Error::InvalidArgument("push kernel: inconsistent batch axes");
  auto sd = element_dims(succ, bit(batched, 2));
  if (sd.size() != 3 || product(element_dims(prob, bit(batched, 1))) != product(sd) ||
      product(element_dims(x, bit(batched, 0))) != sd[1] * sd[2] || out->element_count() % n != 0 ||
      out->element_count() == 0)
    return ffi::Error::InvalidArgument("push kernel: x [A, S], prob / succ [B, A, S], out [R]");
  const int64_t B = sd[0], AS = sd[1] * sd[2], R = static_cast<int64_t>(out->element_count()) / n;
  const int64_t sx = bit(batched, 0) ? AS : 0, sp = bit(batched, 1) ? B * AS : 0, ss = bit(batched, 2) ? B * AS : 0;
  const T* xs = x.typed_data();
  const T* p = prob.typed_data();
  const int32_t* to = succ.typed_data();
  T* o = out->typed_data();
  if (batched == 0) {
    push_one(&pool, threads, xs, p, to, B, AS, R, o);
    return ffi::Error::Success();
  }
  parallel_chunks(pool, threads, n, [&](int64_t m) {
    push_one<T>(nullptr, 1, xs + m * sx, p + m * sp, to + m * ss, B, AS, R, o + m * R);
  });
  return ffi::Error::Success();
}

}  // namespace

// The arguments the backup kernels share: V_{t+1}, the reward and the discount (with the boundary
// values where the kernel returns V), then the MDP's successors, probabilities, policy mask and
// terminal states.
#define MJ_STEP_ARGS(DT) \
  .Arg<ffi::Buffer<DT>>() /* v_next */ .Arg<ffi::Buffer<DT>>() /* reward */ .Arg<ffi::Buffer<DT>>() /* discount */
#define MJ_MDP_ARGS(DT)                                                                        \
  .Arg<ffi::Buffer<ffi::S32>>() /* successors */ .Arg<ffi::Buffer<DT>>() /* probabilities */ \
      .Arg<ffi::Buffer<ffi::PRED>>() /* policy mask */ .Arg<ffi::Buffer<ffi::PRED>>() /* terminal */

#define MJ_VALUE(name, DT)                                                                  \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, ValueImpl<DT>,                                        \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>() MJ_STEP_ARGS(DT)                \
                                    .Arg<ffi::Buffer<DT>>() /* v_terminal */ MJ_MDP_ARGS(DT) \
                                    .Attr<int32_t>("causal")                                \
                                    .Attr<int32_t>("threads")                               \
                                    .Attr<int32_t>("batched")                               \
                                    .Ret<ffi::Buffer<DT>>())

#define MJ_VJP(name, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, VjpImpl<DT>,                            \
                                ffi::Ffi::Bind()                              \
                                    .Ctx<ffi::ThreadPool>()                   \
                                    .Arg<ffi::Buffer<DT>>() /* ct */          \
                                    MJ_STEP_ARGS(DT) MJ_MDP_ARGS(DT)          \
                                    .Attr<int32_t>("causal")                  \
                                    .Attr<int32_t>("threads")                 \
                                    .Attr<int32_t>("batched")                 \
                                    .Attr<int32_t>("split")                   \
                                    .Ret<ffi::Buffer<DT>>() /* ct_v_next */   \
                                    .Ret<ffi::Buffer<DT>>() /* ct_reward */   \
                                    .Ret<ffi::Buffer<DT>>()) /* scratch */

#define MJ_VJP_TANGENT(name, DT)                                               \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, TangentImpl<DT>,                         \
                                ffi::Ffi::Bind()                               \
                                    .Ctx<ffi::ThreadPool>()                    \
                                    .Arg<ffi::Buffer<DT>>() /* ct */           \
                                    MJ_STEP_ARGS(DT) MJ_MDP_ARGS(DT)           \
                                    .Arg<ffi::Buffer<DT>>() /* dct */          \
                                    .Arg<ffi::Buffer<DT>>() /* dv_next */      \
                                    .Arg<ffi::Buffer<DT>>() /* dreward */      \
                                    .Attr<int32_t>("causal")                   \
                                    .Attr<int32_t>("threads")                  \
                                    .Attr<int32_t>("batched")                  \
                                    .Ret<ffi::Buffer<DT>>() /* d_ct_v_next */  \
                                    .Ret<ffi::Buffer<DT>>()) /* d_ct_reward */

#define MJ_POLICY(name, DT)                                                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, PolicyImpl<DT>,                                       \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>() MJ_STEP_ARGS(DT)                \
                                    .Arg<ffi::Buffer<DT>>() /* v_terminal */ MJ_MDP_ARGS(DT) \
                                    .Arg<ffi::Buffer<ffi::PRED>>() /* dead end */           \
                                    .Attr<int32_t>("causal")                                \
                                    .Attr<int32_t>("threads")                               \
                                    .Attr<int32_t>("batched")                               \
                                    .Ret<ffi::Buffer<DT>>() /* v */                         \
                                    .Ret<ffi::Buffer<DT>>() /* pi */                        \
                                    .Ret<ffi::Buffer<DT>>()) /* log pi */

#define MJ_PUSH(name, DT)                                                   \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, PushImpl<DT>,                         \
                                ffi::Ffi::Bind()                            \
                                    .Ctx<ffi::ThreadPool>()                 \
                                    .Arg<ffi::Buffer<DT>>()       /* x */   \
                                    .Arg<ffi::Buffer<DT>>()       /* prob */\
                                    .Arg<ffi::Buffer<ffi::S32>>() /* succ */\
                                    .Attr<int32_t>("threads")               \
                                    .Attr<int32_t>("batched")               \
                                    .Ret<ffi::Buffer<DT>>())

// maxent_jax/_kernels/__init__.py compiles this file once per dtype, in parallel (-DMJ_DTYPE_F32,
// -DMJ_DTYPE_F64: each half of the build's time), and links the two objects; without either
// macro it defines every handler.
#if !defined(MJ_DTYPE_F64) || defined(MJ_DTYPE_F32)
MJ_VALUE(MjSoftBackupValueF32, ffi::F32);
MJ_VJP(MjSoftBackupVjpF32, ffi::F32);
MJ_VJP_TANGENT(MjSoftBackupVjpTangentF32, ffi::F32);
MJ_POLICY(MjSoftBackupPolicyF32, ffi::F32);
MJ_PUSH(MjPushF32, ffi::F32);
#endif
#if !defined(MJ_DTYPE_F32) || defined(MJ_DTYPE_F64)
MJ_VALUE(MjSoftBackupValueF64, ffi::F64);
MJ_VJP(MjSoftBackupVjpF64, ffi::F64);
MJ_VJP_TANGENT(MjSoftBackupVjpTangentF64, ffi::F64);
MJ_POLICY(MjSoftBackupPolicyF64, ffi::F64);
MJ_PUSH(MjPushF64, ffi::F64);
#endif
