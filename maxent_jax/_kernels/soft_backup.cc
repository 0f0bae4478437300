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
// returns v with pi and log pi (soft_value_iteration's step); MjPush* is the visitation's forward
// step. All four run in chunks of states on XLA's threads. float32 runs eight states at a time in vector
// registers (GCC / Clang vector extensions; GCC's auto-vectoriser left the plain loop scalar),
// with exp and log by polynomials; float64 runs the plain loop with std::exp / std::log.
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

template <typename T>
struct Backup {
  int64_t S;
  int64_t G;          // columns of the values: [S] is G = 1, [S, G] a batch sharing the MDP
  const T* v_next;    // [S] or [S, G]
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
  static V gather(const T* v, const int32_t* idx) { return v[*idx]; }
  static M mask(const bool* p) { return *p; }
  static M splat_mask(bool b) { return b; }
  static T sum(V x) { return x; }
  static M greater(V a, T b) { return a > b; }
  static V select(M c, V a, V b) { return c ? a : b; }
  static M and_not(M a, M b) { return a && !b; }
  static bool any(M a) { return a; }
  static V splat(T x) { return x; }
  static V max(V a, V b) { return a > b ? a : b; }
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
  static V gather(const float* v, const int32_t* p) {
    v8i i;
    __builtin_memcpy(&i, p, sizeof i);
    return V{v[i[0]], v[i[1]], v[i[2]], v[i[3]], v[i[4]], v[i[5]], v[i[6]], v[i[7]]};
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
  static M greater(V a, float b) { return a > b; }
  static V select(M c, V a, V b) { return c ? a : b; }
  static M and_not(M a, M b) { return a & ~b; }
  static bool any(M a) {
    bool r = false;
    for (int l = 0; l < kWidth; ++l) r |= a[l] != 0;
    return r;
  }
  static V splat(float x) { return V{x, x, x, x, x, x, x, x}; }
  static V max(V a, V b) { return a > b ? a : b; }
  // exp(x), x <= 0: x = n ln 2 + r, |r| <= ln 2 / 2; exp(r) by its degree-7 Taylor polynomial
  // (relative error < 2e-8), times 2^n built in the exponent bits; 0 below -87 (a softmax weight
  // under 1.6e-38 next to the max's 1, which float32 cannot tell from 0).
  static V exp_nonpositive(V x) {
    const M keep = x > -87.0f;
    x = keep ? x : splat(-87.0f);
    const V magic = splat(12582912.0f);  // 1.5 * 2^23: adding and subtracting it rounds
    const V n = (x * 1.44269504088896341f + magic) - magic;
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
  // by its series to z^9 (relative error < 4e-10).
  static V log_total(V x) {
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
    return __builtin_convertvector(k, v8f) * 0.693147180559945309f + 2.0f * z * s;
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
    const V kept = Ops::select(Ops::greater(q[a], static_cast<T>(kImpossible)), q[a], neg);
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
  V discount() const { return k.per_state_discount ? Ops::load(k.discount + s) : Ops::splat(k.discount[0]); }
  V reward(int a) const { return Ops::load(k.reward + a * k.S + s); }
  typename Ops::M policy_mask(int a) const { return Ops::mask(k.pmask + a * k.S + s); }
  V continuation(int a) const {
    if (!kCausal) return Ops::gather(k.v_next, k.succ + a * k.S + s);
    V c = Ops::splat(0);
    for (int b = 0; b < k.B; ++b) {
      const int64_t i = (static_cast<int64_t>(b) * A + a) * k.S + s;
      c = c + Ops::load(k.prob + i) * Ops::gather(k.v_next, k.succ + i);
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
    if (!kCausal) return Ops::load(k.v_next + k.succ[a * k.S + s] * k.G + c);
    V cont = Ops::splat(0);
    for (int b = 0; b < k.B; ++b) {
      const int64_t i = (static_cast<int64_t>(b) * A + a) * k.S + s;
      cont = cont + Ops::splat(k.prob[i]) * Ops::load(k.v_next + k.succ[i] * k.G + c);
    }
    return cont;
  }
};

template <typename Ops, typename T, int A, bool kCausal>
inline void softmax(const Backup<T>& k, int64_t s, typename Ops::V* q, typename Ops::V* e,
                    typename Ops::V& m, typename Ops::V& total, typename Ops::V* x = nullptr) {
  softmax_at<Ops, T, A>(StatesAt<Ops, T, A, kCausal>{k, s}, q, e, m, total, x);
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
                 Ops::select(Ops::greater(q[a], static_cast<T>(kImpossible)), e[a] * scale, zero));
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
          ct_v[to[s]] += d * (kCausal ? p[s] : T(1)) * g[s];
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
      const V g = Ops::select(Ops::greater(q[a], static_cast<T>(kImpossible)), e[a] * scale, zero);
      ct_r_s[a] += Ops::sum(g);
      for (int b = 0; b < (kCausal ? k.B : 1); ++b) {
        const int64_t i = (static_cast<int64_t>(b) * A + a) * S + s;
        T* row = ct_v + k.succ[i] * G + c;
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

template <ffi::DataType DT>
ffi::Error make_backup(ffi::Buffer<DT>& v_next, ffi::Buffer<DT>& reward, ffi::Buffer<DT>& discount,
                       ffi::Buffer<ffi::S32>& succ, ffi::Buffer<DT>& prob,
                       ffi::Buffer<ffi::PRED>& pmask, ffi::Buffer<ffi::PRED>& terminal,
                       int32_t causal, Backup<ffi::NativeType<DT>>* k, int* a) {
  auto sd = succ.dimensions();
  if (sd.size() != 3) return ffi::Error::InvalidArgument("successors must be [B, A, S]");
  const int b = static_cast<int>(sd[0]);
  *a = static_cast<int>(sd[1]);
  const int64_t S = sd[2];
  const int64_t nd = static_cast<int64_t>(discount.element_count());
  auto vd = v_next.dimensions();
  const int64_t G = vd.size() == 2 ? vd[1] : 1;
  const int64_t nt = static_cast<int64_t>(terminal.element_count());
  if (vd.size() < 1 || vd.size() > 2 || vd[0] != S ||
      static_cast<int64_t>(reward.element_count()) != *a * S ||
      static_cast<int64_t>(pmask.element_count()) != *a * S || (nt != S && nt != S * G) ||
      prob.element_count() != succ.element_count() || (nd != 1 && nd != S))
    return ffi::Error::InvalidArgument("soft backup kernel: inconsistent shapes");
  if (!causal && b != 1) return ffi::Error::InvalidArgument("ziebart2008 takes one successor");
  if (*a < 1 || *a > 8 || b < 1 || b > 16)
    return ffi::Error::InvalidArgument("soft backup kernel: 1-8 actions, 1-16 successors");
  *k = Backup<ffi::NativeType<DT>>{S, G, v_next.typed_data(), reward.typed_data(),
                                   discount.typed_data(), succ.typed_data(), prob.typed_data(),
                                   pmask.typed_data(), terminal.typed_data(), G > 1 && nt == S * G,
                                   b, nd == S};
  return ffi::Error::Success();
}

// V_t [S] or [S, G] from V_{t+1} (the likelihood's step), the states in chunks on XLA's threads:
// each chunk writes its own states' values, so the result does not depend on the threads.
template <ffi::DataType DT>
ffi::Error ValueImpl(ffi::ThreadPool pool, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                     ffi::Buffer<DT> discount, ffi::Buffer<DT> v_terminal, ffi::Buffer<ffi::S32> succ,
                     ffi::Buffer<DT> prob, ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal,
                     int32_t causal, int32_t threads, ffi::ResultBuffer<DT> v) {
  using T = ffi::NativeType<DT>;
  Backup<T> k;
  int a;
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, &k, &a);
  if (err.failure()) return err;
  if (static_cast<int64_t>(v_terminal.element_count()) != k.S * k.G)
    return ffi::Error::InvalidArgument("soft backup kernel: v_terminal must be shaped as v_next");
  const int64_t size = state_chunk_size(k, a);
  const int64_t chunks = (k.S + size - 1) / size;
  const T* vt = v_terminal.typed_data();
  T* out = v->typed_data();
  parallel_chunks(pool, threads, chunks, [&](int64_t c) {
    RunValue<T> f{k, vt, c * size, std::min(k.S, (c + 1) * size), out};
    dispatch<T, 1>(a, causal != 0, f);
  });
  return ffi::Error::Success();
}

// The cotangents of V_{t+1} and of the reward from that of V_t (the likelihood's reverse step).
// With a scratch buffer shaped as v_next (the lowering passes one for large backups, else a [0]
// one), in two chunks of states on XLA's threads: the first scatters into ct_v, the second into
// the scratch, which is then added to ct_v (in row chunks); which thread runs a chunk never
// changes the result. ct_r's rows are each one chunk's.
template <ffi::DataType DT>
ffi::Error VjpImpl(ffi::ThreadPool pool, ffi::Buffer<DT> ct, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                   ffi::Buffer<DT> discount, ffi::Buffer<ffi::S32> succ, ffi::Buffer<DT> prob,
                   ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal, int32_t causal,
                   int32_t threads, ffi::ResultBuffer<DT> ct_v, ffi::ResultBuffer<DT> ct_r,
                   ffi::ResultBuffer<DT> scratch) {
  using T = ffi::NativeType<DT>;
  Backup<T> k;
  int a;
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, &k, &a);
  if (err.failure()) return err;
  const int64_t n = k.S * k.G, n_scratch = static_cast<int64_t>(scratch->element_count());
  if (static_cast<int64_t>(ct.element_count()) != n || (n_scratch != 0 && n_scratch != n))
    return ffi::Error::InvalidArgument("soft backup kernel: ct and the scratch (or [0]) must be shaped as v_next");
  const int64_t chunks = n_scratch ? 2 : 1;
  const int64_t size = chunks == 1 ? k.S : ((k.S + 1) / 2 + 7) / 8 * 8;  // a multiple of 8
  T* out_v = ct_v->typed_data();
  T* out_r = ct_r->typed_data();
  T* part = n_scratch ? scratch->typed_data() : nullptr;
  parallel_chunks(pool, threads, chunks, [&](int64_t c) {
    T* dst = c == 0 ? out_v : part;
    for (int64_t i = 0; i < n; ++i) dst[i] = 0;
    RunVjp<T> f{k, ct.typed_data(), std::min(k.S, c * size), std::min(k.S, (c + 1) * size), dst, out_r};
    dispatch<T, 1>(a, causal != 0, f);
  });
  if (part) {
    const int64_t rows = chunk_size(n, 65536, 8);
    parallel_chunks(pool, threads, (n + rows - 1) / rows, [&](int64_t c) {
      for (int64_t i = c * rows, end = std::min(n, (c + 1) * rows); i < end; ++i) out_v[i] += part[i];
    });
  }
  return ffi::Error::Success();
}

// dst[to[j]] += p[j] x[j] for j in [j0, j1), in that order; float32 forms eight products at a
// time in a vector register (the scalar loop, which GCC left scalar, took ~30 % longer).
template <typename T>
inline void push_row(const T* p, const int32_t* to, const T* x, int64_t j0, int64_t j1, T* dst) {
  int64_t j = j0;
  if constexpr (std::is_same_v<T, float>) {
    for (; j + Vec8::kWidth <= j1; j += Vec8::kWidth) {
      const v8f u = Vec8::load(p + j) * Vec8::load(x + j);
      for (int l = 0; l < Vec8::kWidth; ++l) dst[to[j + l]] += u[l];
    }
  }
  for (; j < j1; ++j) {
    const T u = p[j] * x[j];
    dst[to[j]] += u;
  }
}

// V_t, pi_t and log pi_t [A, S] from V_{t+1} [S] (maxent_jax/_backup.py, soft_policy: the step of
// soft_value_iteration's backward pass), the states in chunks on XLA's threads.
template <ffi::DataType DT>
ffi::Error PolicyImpl(ffi::ThreadPool pool, ffi::Buffer<DT> v_next, ffi::Buffer<DT> reward,
                      ffi::Buffer<DT> discount, ffi::Buffer<DT> v_terminal, ffi::Buffer<ffi::S32> succ,
                      ffi::Buffer<DT> prob, ffi::Buffer<ffi::PRED> pmask, ffi::Buffer<ffi::PRED> terminal,
                      ffi::Buffer<ffi::PRED> dead_end, int32_t causal, int32_t threads, ffi::ResultBuffer<DT> v,
                      ffi::ResultBuffer<DT> pi, ffi::ResultBuffer<DT> log_pi) {
  using T = ffi::NativeType<DT>;
  Backup<T> k;
  int a;
  ffi::Error err = make_backup<DT>(v_next, reward, discount, succ, prob, pmask, terminal, causal, &k, &a);
  if (err.failure()) return err;
  // pi or log pi shaped [0]: an output the program does not use, not computed
  const int64_t n_pi = static_cast<int64_t>(pi->element_count());
  const int64_t n_log_pi = static_cast<int64_t>(log_pi->element_count());
  if (k.G != 1 || static_cast<int64_t>(v_terminal.element_count()) != k.S ||
      static_cast<int64_t>(dead_end.element_count()) != k.S || (n_pi != 0 && n_pi != a * k.S) ||
      (n_log_pi != 0 && n_log_pi != a * k.S))
    return ffi::Error::InvalidArgument("soft policy kernel: v_next, v_terminal, dead_end [S]; pi, log pi [A, S] or [0]");
  const int64_t size = state_chunk_size(k, a);
  const int64_t chunks = (k.S + size - 1) / size;
  const T* vt = v_terminal.typed_data();
  const bool* dead = dead_end.typed_data();
  T* out_v = v->typed_data();
  T* out_pi = n_pi ? pi->typed_data() : nullptr;
  T* out_log_pi = n_log_pi ? log_pi->typed_data() : nullptr;
  parallel_chunks(pool, threads, chunks, [&](int64_t c) {
    RunPolicy<T> f{k, vt, dead, c * size, std::min(k.S, (c + 1) * size), out_v, out_pi, out_log_pi};
    dispatch<T, 1>(a, causal != 0, f);
  });
  return ffi::Error::Success();
}

// The sparse forward step of the visitation (maxent_jax/_push.py, push_rows):
// out[succ_b(a, s)] += p_b(a, s) x(a, s) over all (b, a, s), in that order (XLA's scatter's),
// in chunks of that order on XLA's threads: each chunk adds into its own [S] (the first into out),
// and the chunks' sums are added in their order, so the result does not depend on the threads.
template <ffi::DataType DT>
ffi::Error PushImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> prob, ffi::Buffer<ffi::S32> succ,
                    int32_t threads, ffi::ResultBuffer<DT> out) {
  using T = ffi::NativeType<DT>;
  auto sd = succ.dimensions();
  if (sd.size() != 3 || prob.element_count() != succ.element_count() ||
      static_cast<int64_t>(x.element_count()) != sd[1] * sd[2] ||
      static_cast<int64_t>(out->element_count()) != sd[2])
    return ffi::Error::InvalidArgument("push kernel: x [A, S], prob / succ [B, A, S], out [S]");
  const int64_t B = sd[0], AS = sd[1] * sd[2], S = sd[2];
  const T* xs = x.typed_data();
  const T* p = prob.typed_data();
  const int32_t* to = succ.typed_data();
  T* o = out->typed_data();
  // a chunk's own [S] costs S writes and S adds: chunks of at least 8 S updates
  const int64_t N = B * AS, size = chunk_size(N, std::max<int64_t>(32768, 8 * S), 1);
  const int64_t chunks = (N + size - 1) / size;
  std::vector<T> partial((chunks - 1) * S);
  parallel_chunks(pool, threads, chunks, [&](int64_t c) {
    T* dst = c == 0 ? o : partial.data() + (c - 1) * S;
    for (int64_t s = 0; s < S; ++s) dst[s] = 0;
    const int64_t lo = c * size, hi = std::min(N, lo + size);
    for (int64_t b = lo / AS; b < B && b * AS < hi; ++b) {
      const int64_t j0 = std::max<int64_t>(lo - b * AS, 0), j1 = std::min(hi - b * AS, AS);
      push_row(p + b * AS, to + b * AS, xs, j0, j1, dst);
    }
  });
  for (int64_t c = 1; c < chunks; ++c) {
    const T* src = partial.data() + (c - 1) * S;
    for (int64_t s = 0; s < S; ++s) o[s] += src[s];
  }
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
                                    .Ret<ffi::Buffer<DT>>())

#define MJ_VJP(name, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, VjpImpl<DT>,                            \
                                ffi::Ffi::Bind()                              \
                                    .Ctx<ffi::ThreadPool>()                   \
                                    .Arg<ffi::Buffer<DT>>() /* ct */          \
                                    MJ_STEP_ARGS(DT) MJ_MDP_ARGS(DT)          \
                                    .Attr<int32_t>("causal")                  \
                                    .Attr<int32_t>("threads")                 \
                                    .Ret<ffi::Buffer<DT>>() /* ct_v_next */   \
                                    .Ret<ffi::Buffer<DT>>() /* ct_reward */   \
                                    .Ret<ffi::Buffer<DT>>()) /* scratch */

#define MJ_POLICY(name, DT)                                                                 \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, PolicyImpl<DT>,                                       \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>() MJ_STEP_ARGS(DT)                \
                                    .Arg<ffi::Buffer<DT>>() /* v_terminal */ MJ_MDP_ARGS(DT) \
                                    .Arg<ffi::Buffer<ffi::PRED>>() /* dead end */           \
                                    .Attr<int32_t>("causal")                                \
                                    .Attr<int32_t>("threads")                               \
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
                                    .Ret<ffi::Buffer<DT>>())

// maxent_jax/_kernels/__init__.py compiles this file once per dtype, in parallel (-DMJ_DTYPE_F32,
// -DMJ_DTYPE_F64: each half of the build's time), and links the two objects; without either
// macro it defines every handler.
#if !defined(MJ_DTYPE_F64) || defined(MJ_DTYPE_F32)
MJ_VALUE(MjSoftBackupValueF32, ffi::F32);
MJ_VJP(MjSoftBackupVjpF32, ffi::F32);
MJ_POLICY(MjSoftBackupPolicyF32, ffi::F32);
MJ_PUSH(MjPushF32, ffi::F32);
#endif
#if !defined(MJ_DTYPE_F32) || defined(MJ_DTYPE_F64)
MJ_VALUE(MjSoftBackupValueF64, ffi::F64);
MJ_VJP(MjSoftBackupVjpF64, ffi::F64);
MJ_POLICY(MjSoftBackupPolicyF64, ffi::F64);
MJ_PUSH(MjPushF64, ffi::F64);
#endif
