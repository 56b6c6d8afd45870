// The swarm task's step and observation, one environment at a time, compiled (envs/native.py builds it).
//
// Why by hand: the batched tensor kernel (envs/kernel.py) needs about a hundred tensor operations
// per step, and at B = 1024 a third of its time goes to copying between its batch-last workspace
// and the batch-first outputs. Here every environment is stepped in one pass over its few dozen
// numbers, straight from the workspace into the outputs, so the step costs what its arithmetic
// costs. The formulas are the batched kernel's, operation for operation, in float32 (the parity
// tests compare both to 1e-5); the rules themselves are written once, in envs/rules.py.
//
// Layouts (B environments, n UAVs, m obstacles, V = n + m, W waypoints, K = V - 1):
//   workspace (batch-last): objects [V + n, 4, B] (x, y, dx, dy: UAVs, obstacles, each UAV's target),
//   heading_plus_pi [n, B], heading_unit [n, 2, B], arrived / active / turn_scale / step_length /
//   wp_not_last [n, B], wp_index [n, B] int64, current_wp [n, 4, B], waypoints [n, W, 4, B],
//   present / pair_penalty [V, B], state [S, B] (the obstacles' velocity rows are read from it);
//   outputs (batch-first): observation [B, n, V, 4, 2], visible [B, n, V], state [B, S].
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();

struct Rules {
  int64_t n, m, W, S;
  bool use_fov, reward_min, reward_to_target, timeout_terminates, exit_terminates, absorbing, observe_time;
  int64_t max_steps;
  float range2, cos_half_fov, inv_range, inv_speed_dt, target_r2, safety2_uu, safety2_uo, arena_w, arena_l,
      inv_w, inv_l, r_energy, r_collide, r_target, r_exit, no_pair, inv_n, two_pi, pi, three_half_pi,
      minus_inv_max_steps;
};

// torch.remainder for floats: fmod, moved into the divisor's sign
inline float remainder(float a, float b) {
  float mod = std::fmod(a, b);
  if (mod != 0.0f && ((b < 0.0f) != (mod < 0.0f))) mod += b;
  return mod;
}

// `count` rows of `bytes` each, `src_stride` apart, into one contiguous run at dst; the common small sizes (a
// flag, a scalar, a UAV's values) as fixed-size copies: most rows an environment's outputs are copied in are
// a few bytes, where a call of memcpy costs more than the copy
template <int64_t N>
inline void copy_rows(char* dst, const char* src, int64_t count, int64_t src_stride) {
  for (int64_t k = 0; k < count; ++k) std::memcpy(dst + k * N, src + k * src_stride, N);
}

inline void copy_rows_plain(char* dst, const char* src, int64_t count, int64_t src_stride, int64_t bytes) {
  switch (bytes) {
    case 1: copy_rows<1>(dst, src, count, src_stride); break;
    case 4: copy_rows<4>(dst, src, count, src_stride); break;
    case 8: copy_rows<8>(dst, src, count, src_stride); break;
    case 12: copy_rows<12>(dst, src, count, src_stride); break;
    default:
      for (int64_t k = 0; k < count; ++k) std::memcpy(dst + k * bytes, src + k * src_stride, bytes);
  }
}

// one row of `bytes`
inline void copy_row(char* dst, const char* src, int64_t bytes) { copy_rows_plain(dst, src, 1, 0, bytes); }

class Kernel {
 public:
  Kernel(std::vector<int64_t> ints, std::vector<double> floats, std::vector<torch::Tensor> ws)
      : ws_(std::move(ws)) {
    TORCH_CHECK(ints.size() == 12 && floats.size() == 21, "native kernel: wrong number of parameters");
    r_.n = ints[0], r_.m = ints[1], r_.W = ints[2], r_.S = ints[3], r_.use_fov = ints[4], r_.reward_min = ints[5];
    r_.reward_to_target = ints[6], r_.timeout_terminates = ints[7], r_.exit_terminates = ints[8];
    r_.absorbing = ints[9], r_.observe_time = ints[10], r_.max_steps = ints[11];
    float* f[] = {&r_.range2, &r_.cos_half_fov, &r_.inv_range, &r_.inv_speed_dt, &r_.target_r2, &r_.safety2_uu,
                  &r_.safety2_uo, &r_.arena_w, &r_.arena_l, &r_.inv_w, &r_.inv_l, &r_.r_energy, &r_.r_collide,
                  &r_.r_target, &r_.r_exit, &r_.no_pair, &r_.inv_n, &r_.two_pi, &r_.pi, &r_.three_half_pi,
                  &r_.minus_inv_max_steps};
    for (size_t k = 0; k < floats.size(); ++k) *f[k] = static_cast<float>(floats[k]);
    TORCH_CHECK(ws_.size() == 14, "native kernel: expected 14 workspace tensors");
    // every table [..., B] with its rows S_ apart (envs/workspace.py, batch_stride) and dense otherwise
    B_ = ws_[0].size(-1), S_ = ws_[0].stride(-2);
    for (auto& t : ws_) {
      bool ok = t.device().is_cpu() && t.dim() >= 2 && t.size(-1) == B_ && t.stride(-1) == 1 && t.stride(-2) == S_;
      for (int64_t d = t.dim() - 3; d >= 0 && ok; --d) ok = t.stride(d) == t.stride(d + 1) * t.size(d + 1);
      TORCH_CHECK(ok, "native kernel: workspace tables must be CPU [..., B] with their rows one stride apart");
    }
    for (size_t k = 0; k < ws_.size(); ++k)
      ptr_.push_back(k == 8 ? nullptr : ws_[k].data_ptr<float>());
    wp_index_ = ws_[8].data_ptr<int64_t>();
    const int64_t n = r_.n, V = r_.n + r_.m;
    // per UAV: the other objects in observation order, then its own target row
    columns_.resize(n * V);
    for (int64_t i = 0; i < n; ++i) {
      int64_t c = 0;
      for (int64_t j = 0; j < V; ++j)
        if (j != i) columns_[i * V + c++] = j;
      columns_[i * V + c] = V + i;
    }
  }

  // One step of every environment with `action` [B, n] (finite); metrics in METRIC_KEYS order.
  // Returns observation, visible, state, done, terminated, truncated, individual_reward, reward,
  // then the new metrics (fresh tensors).
  std::vector<torch::Tensor> step(const torch::Tensor& action, const std::vector<torch::Tensor>& metric) {
    std::vector<torch::Tensor> outs;
    for (const auto& shape : output_shapes())
      outs.push_back(torch::empty(shape.first, torch::TensorOptions().dtype(shape.second)));
    TORCH_CHECK(step_into(action, metric, outs, c10::nullopt) >= 0, "native kernel: action contains NaN or inf");
    return outs;
  }

  // The same step, written into the given outputs (in step's order) instead of fresh tensors. Each
  // output and metric is [B, ...] with contiguous rows at any row stride (a slot of a rollout's stage).
  // Returns the number of environments the step finished (done), their indices in `finished` where given
  // (int64 [B], ascending); -1, with nothing changed, where an action is NaN or infinite.
  int64_t step_into(const torch::Tensor& action, const std::vector<torch::Tensor>& metric,
                    const std::vector<torch::Tensor>& outs, const c10::optional<torch::Tensor>& finished) {
    const int64_t B = B_, n = r_.n, V = r_.n + r_.m;
    TORCH_CHECK(action.dtype() == torch::kFloat32 && action.is_contiguous() && action.numel() == B * n,
                "native kernel: action must be a contiguous float32 [B, n]");
    TORCH_CHECK(!finished.has_value() || (finished->dtype() == torch::kInt64 && finished->is_contiguous() &&
                                          finished->numel() == B && finished->device().is_cpu()),
                "native kernel: finished must be a contiguous int64 [B]");
    {
      const float* a = action.data_ptr<float>();
      for (int64_t k = 0; k < B * n; ++k)
        if (!std::isfinite(a[k])) return -1;
    }
    const auto shapes = output_shapes();
    TORCH_CHECK(metric.size() == 8 && outs.size() == shapes.size(),
                "native kernel: expected 8 metrics and 16 outputs");
    std::vector<Rows> o;
    for (size_t k = 0; k < shapes.size(); ++k) o.push_back(rows_of(outs[k], shapes[k]));
    const auto ms = metric_shapes();
    std::vector<Rows> mi;
    for (size_t k = 0; k < ms.size(); ++k) mi.push_back(rows_of(metric[k], ms[k]));
    const float* act = action.data_ptr<float>();
    at::parallel_for(0, B, 64, [&](int64_t begin, int64_t end) {
      Scratch s(n, V);
      for (int64_t b = begin; b < end; ++b) {
        // the output rows of the environment 8 ahead, fetched for writing: sixteen output streams (and the
        // workspace's) are more than the hardware prefetcher follows, and a rollout's stage slot is cold
        if (b + 8 < end)
          for (size_t k = 0; k < o.size(); ++k) {
            const char* row = o[k].at<char>(b + 8);
            for (int64_t at = 0; at < o[k].row_bytes; at += 64) __builtin_prefetch(row + at, 1, 3);
          }
        const int64_t stp = mi[7].at<int64_t>(b)[0] + 1;
        Step st = step_one(b, act + b * n, s, stp, mi[4].at<float>(b), mi[5].at<float>(b), o[12].at<float>(b),
                           o[13].at<float>(b));
        const float team = st.team;
        float *o_ri = o[6].at<float>(b), *o_rew = o[7].at<float>(b);
        for (int64_t i = 0; i < n; ++i) o_ri[i] = s.r[i], o_rew[i] = team;
        o[3].at<bool>(b)[0] = st.terminated || st.truncated, o[4].at<bool>(b)[0] = st.terminated;
        o[5].at<bool>(b)[0] = st.truncated;
        o[8].at<float>(b)[0] = std::min(mi[0].at<float>(b)[0], st.min_uo);
        o[9].at<float>(b)[0] = std::min(mi[1].at<float>(b)[0], st.min_uu);
        o[10].at<bool>(b)[0] = mi[2].at<bool>(b)[0] || st.hit, o[11].at<bool>(b)[0] = mi[3].at<bool>(b)[0] || st.success;
        o[14].at<float>(b)[0] = mi[6].at<float>(b)[0] + team;
        o[15].at<int64_t>(b)[0] = stp;
        observe_one(b, s, stp, o[0].at<float>(b), o[1].at<bool>(b), o[2].at<float>(b));
      }
    });
    int64_t count = 0;
    int64_t* idx = finished.has_value() ? finished->data_ptr<int64_t>() : nullptr;
    for (int64_t b = 0; b < B; ++b)
      if (o[3].at<bool>(b)[0]) {
        if (idx != nullptr) idx[count] = b;
        ++count;
      }
    return count;
  }

  // The observation of the current state (observation, visible, state) of every environment, or of
  // the environments `idx` (int64): in their rows of B (the other rows zero), or with `compact` in
  // k = len(idx) rows. Sets the observed environments' headings' unit vectors and the UAVs'
  // displacements over a step at them, as the batched kernel's prepare_observation does.
  std::vector<torch::Tensor> observe(const torch::Tensor& steps, const c10::optional<torch::Tensor>& idx,
                                     bool compact) {
    const bool dense = !idx.has_value() || compact;  // every output row gets written
    const int64_t R = dense && idx.has_value() ? idx->numel() : B_;
    const auto shapes = output_shapes();
    std::vector<torch::Tensor> outs;
    for (int64_t k = 0; k < 3; ++k) {
      auto shape = shapes[k].first;
      shape[0] = R;
      auto options = torch::TensorOptions().dtype(shapes[k].second);
      outs.push_back(dense ? torch::empty(shape, options) : torch::zeros(shape, options));
    }
    observe_into(steps, idx, outs, compact);
    return outs;
  }

  // The same observation written into `outs` (observation, visible, state: [R, ...] with contiguous
  // rows at any row stride): environment idx[k] into row k with `compact`, else into its own row.
  void observe_into(const torch::Tensor& steps, const c10::optional<torch::Tensor>& idx,
                    const std::vector<torch::Tensor>& outs, bool compact) {
    const int64_t B = B_, n = r_.n, V = r_.n + r_.m;
    const bool all = !idx.has_value();
    torch::Tensor rows;
    if (!all) rows = idx->to(torch::kInt64).contiguous();
    const int64_t count = all ? B : rows.numel();
    const int64_t* row = all ? nullptr : rows.data_ptr<int64_t>();
    const int64_t R = compact && !all ? count : B;
    const auto shapes = output_shapes();
    TORCH_CHECK(outs.size() == 3, "native kernel: observe writes 3 outputs");
    Rows steps_in = rows_of(steps, {{B}, torch::kInt64});
    Rows o[3];
    for (int64_t k = 0; k < 3; ++k) {
      auto shape = shapes[k];
      shape.first[0] = R;
      o[k] = rows_of(outs[k], shape);
    }
    at::parallel_for(0, count, 64, [&](int64_t begin, int64_t end) {
      Scratch s(n, V);
      for (int64_t k = begin; k < end; ++k) {
        const int64_t b = all ? k : row[k];
        TORCH_CHECK(b >= 0 && b < B, "native kernel: environment index out of range");
        headings_one(b);
        pairs_one(b, s);
        const int64_t dst = compact ? k : b;
        observe_one(b, s, steps_in.at<int64_t>(b)[0], o[0].at<float>(dst), o[1].at<bool>(dst), o[2].at<float>(dst));
      }
    });
  }

 private:
  // rows of a [R, ...] tensor: row r at ptr + r * stride bytes, each row contiguous (row_bytes long)
  struct Rows {
    char* ptr = nullptr;
    int64_t stride = 0, row_bytes = 0;
    template <class T>
    T* at(int64_t r) const { return reinterpret_cast<T*>(ptr + r * stride); }
  };
  using Shape = std::pair<std::vector<int64_t>, c10::ScalarType>;

  static Rows rows_of(const torch::Tensor& t, const Shape& shape) {
    TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == shape.second && t.sizes().vec() == shape.first,
                "native kernel: an output or metric has the wrong shape, dtype or device");
    int64_t expect = 1;
    for (int64_t d = t.dim() - 1; d >= 1; --d) {
      TORCH_CHECK(t.size(d) == 1 || t.stride(d) == expect, "native kernel: rows must be contiguous");
      expect *= t.size(d);
    }
    return Rows{static_cast<char*>(t.data_ptr()), t.stride(0) * static_cast<int64_t>(t.element_size()),
                expect * static_cast<int64_t>(t.element_size())};
  }

  // step's outputs: observation, visible, state, done, terminated, truncated, individual_reward, reward,
  // then the metrics (METRIC_KEYS order)
  std::vector<Shape> output_shapes() const {
    const int64_t B = B_, n = r_.n, V = r_.n + r_.m;
    std::vector<Shape> shapes = {{{B, n, V, 4, 2}, torch::kFloat32}, {{B, n, V}, torch::kBool},
                                 {{B, r_.S}, torch::kFloat32},       {{B, 1}, torch::kBool},
                                 {{B, 1}, torch::kBool},             {{B, 1}, torch::kBool},
                                 {{B, n, 1}, torch::kFloat32},       {{B, n, 1}, torch::kFloat32}};
    for (const auto& m : metric_shapes()) shapes.push_back(m);
    return shapes;
  }

  std::vector<Shape> metric_shapes() const {
    const int64_t B = B_, n = r_.n;
    return {{{B}, torch::kFloat32}, {{B}, torch::kFloat32}, {{B}, torch::kBool},       {{B}, torch::kBool},
            {{B, n}, torch::kFloat32}, {{B, n}, torch::kFloat32}, {{B}, torch::kFloat32}, {{B}, torch::kInt64}};
  }

  // one environment's pair table (column-major like the batched kernel's: UAV i, column c)
  struct Scratch {
    std::vector<float> rx, ry, mx, my, turn, r, to_tx, to_ty, d2t;
    std::vector<char> reached;
    Scratch(int64_t n, int64_t V)
        : rx(n * V), ry(n * V), mx(n * V), my(n * V), turn(n), r(n), to_tx(n), to_ty(n), d2t(n), reached(n) {}
  };
  struct Step {
    float team, min_uu, min_uo;
    bool hit, success, terminated, truncated;
  };

  // workspace tensors, in the order envs/native.py passes them (their storage never moves: the
  // workspace is written in place only, so the pointers are taken once)
  float* objects() const { return ptr_[0]; }
  float* heading() const { return ptr_[1]; }
  float* heading_unit() const { return ptr_[2]; }
  float* arrived() const { return ptr_[3]; }
  float* active() const { return ptr_[4]; }
  float* turn_scale() const { return ptr_[5]; }
  float* step_length() const { return ptr_[6]; }
  float* wp_not_last() const { return ptr_[7]; }
  int64_t* wp_index() const { return wp_index_; }
  float* current_wp() const { return ptr_[9]; }
  float* waypoints() const { return ptr_[10]; }
  float* present() const { return ptr_[11]; }
  float* pair_penalty() const { return ptr_[12]; }
  float* ws_state() const { return ptr_[13]; }  // [S, B]: only the obstacles' velocity rows are read

  float& obj(int64_t row, int64_t ch, int64_t b) const { return objects()[(row * 4 + ch) * S_ + b]; }
  float& nb(float* t, int64_t i, int64_t b) const { return t[i * S_ + b]; }

  // heading_unit and the UAVs' displacements at the current headings (prepare_headings)
  void headings_one(int64_t b) const {
    float *H = heading(), *HU = heading_unit(), *SL = step_length();
    for (int64_t i = 0; i < r_.n; ++i) {
      const float hp = nb(H, i, b);
      const float hx = std::cos(hp - r_.pi), hy = std::cos(hp - r_.three_half_pi);
      HU[(i * 2) * S_ + b] = hx, HU[(i * 2 + 1) * S_ + b] = hy;
      obj(i, 2, b) = hx * nb(SL, i, b), obj(i, 3, b) = hy * nb(SL, i, b);
    }
  }

  // every column's position and displacement relative to each ego UAV (prepare_pairs)
  void pairs_one(int64_t b, Scratch& s) const {
    const int64_t n = r_.n, V = r_.n + r_.m;
    for (int64_t i = 0; i < n; ++i) {
      const float xi = obj(i, 0, b), yi = obj(i, 1, b), dxi = obj(i, 2, b), dyi = obj(i, 3, b);
      for (int64_t c = 0; c < V; ++c) {
        const int64_t j = columns_[i * V + c], p = i * V + c;
        s.rx[p] = obj(j, 0, b) - xi, s.ry[p] = obj(j, 1, b) - yi;
        s.mx[p] = obj(j, 2, b) - dxi, s.my[p] = obj(j, 3, b) - dyi;
      }
    }
  }

  // the move, swept distances, rewards, waypoints and end of episode of environment b; leaves in
  // `s` the positions relative to each ego after the move, for the observation
  Step step_one(int64_t b, const float* act, Scratch& s, int64_t stp, const float* path_in, const float* energy_in,
                float* path_out, float* energy_out) const {
    const int64_t n = r_.n, V = r_.n + r_.m, K = V - 1;
    float *H = heading(), *HU = heading_unit(), *A = arrived(), *ACT = active(), *TS = turn_scale();
    float *SL = step_length(), *WNL = wp_not_last(), *CW = current_wp(), *P = present(), *PP = pair_penalty();
    int64_t* WPI = wp_index();
    // turn, then the displacement over this step
    for (int64_t i = 0; i < n; ++i) {
      float a = act[i];
      a = a > 1.0f ? 1.0f : (a < -1.0f ? -1.0f : a);  // the documented clamp
      const float turn = a * nb(TS, i, b);
      const float hp = remainder(nb(H, i, b) + turn, r_.two_pi);
      nb(H, i, b) = hp;
      s.turn[i] = turn;
    }
    headings_one(b);
    pairs_one(b, s);
    // swept squared distances; collisions leave out pairs with an arrived UAV
    float min_uu = kInf, min_uo = kInf;
    for (int64_t i = 0; i < n; ++i) {
      for (int64_t c = 0; c < V; ++c) {
        const int64_t p = i * V + c, j = columns_[p];
        const float rx = s.rx[p], ry = s.ry[p], mx = s.mx[p], my = s.my[p];
        const float dot = rx * mx + ry * my;
        const float dsq = std::max(mx * mx + my * my, 1e-12f);
        float tau = dot / dsq;
        tau = std::min(std::max(tau, -1.0f), 0.0f);
        const float cx = rx + (-mx) * tau, cy = ry + (-my) * tau;
        const float d2 = cx * cx + cy * cy;
        if (c == K) {
          s.d2t[i] = d2, s.to_tx[i] = rx, s.to_ty[i] = ry;
        } else {
          const float checked = d2 + (nb(PP, j, b) + nb(PP, i, b));
          if (j < n) min_uu = std::min(min_uu, checked);
          else min_uo = std::min(min_uo, checked);
        }
        s.rx[p] = rx + mx, s.ry[p] = ry + my;  // relative positions after the move
      }
    }
    Step st{};
    st.hit = (min_uu < r_.safety2_uu) || (min_uo < r_.safety2_uo);
    // r_i: alignment of the flown direction with the target direction (or the path)
    float team = 0.0f, team_min = kInf;
    for (int64_t i = 0; i < n; ++i) {
      const float hx = HU[(i * 2) * S_ + b], hy = HU[(i * 2 + 1) * S_ + b];
      float ri;
      if (r_.reward_to_target) {
        const float tx = s.to_tx[i], ty = s.to_ty[i];
        const float norm = std::max(std::sqrt(tx * tx + ty * ty), 1e-6f);
        const float dot = tx * hx + ty * hy;
        ri = dot / norm;
      } else {
        ri = hx * CW[(i * 4 + 2) * S_ + b] + hy * CW[(i * 4 + 3) * S_ + b];
      }
      ri = nb(A, i, b) + ri * nb(ACT, i, b);  // arrived UAVs score 1
      const float abs_turn = std::fabs(s.turn[i]);
      if (r_.r_energy != 0.0f) ri = ri - r_.r_energy * abs_turn;
      s.r[i] = ri;
      team += ri, team_min = std::min(team_min, ri);
      path_out[i] = path_in[i] + nb(SL, i, b);
      energy_out[i] = energy_in[i] + abs_turn;
    }
    team = r_.reward_min ? team_min : team * r_.inv_n;
    // waypoints: an intermediate one counts when passed, the final target within the radius
    for (int64_t i = 0; i < n; ++i) {
      const int64_t p = i * V + K;
      const bool near = s.d2t[i] <= r_.target_r2;
      const float past = s.rx[p] * CW[(i * 4 + 2) * S_ + b] + s.ry[p] * CW[(i * 4 + 3) * S_ + b];
      s.reached[i] = nb(ACT, i, b) > 0.0f && (near || (past <= 0.0f && nb(WNL, i, b) > 0.0f));
    }
    for (int64_t row = 0; row < V + n; ++row) {  // move
      obj(row, 0, b) += obj(row, 2, b);
      obj(row, 1, b) += obj(row, 3, b);
    }
    for (int64_t i = 0; i < n; ++i) {
      if (!s.reached[i]) continue;
      if (nb(WNL, i, b) > 0.0f) {
        WPI[i * S_ + b] += 1;
      } else {  // the final target: the UAV hovers and leaves the checks
        nb(A, i, b) = 1.0f, nb(ACT, i, b) = 0.0f, nb(TS, i, b) = 0.0f, nb(SL, i, b) = 0.0f;
        nb(P, i, b) = 0.0f, nb(PP, i, b) = kInf;
      }
      const int64_t w = WPI[i * S_ + b];
      nb(WNL, i, b) = w < r_.W - 1 ? 1.0f : 0.0f;
      for (int64_t ch = 0; ch < 4; ++ch) CW[(i * 4 + ch) * S_ + b] = waypoints()[((i * r_.W + w) * 4 + ch) * S_ + b];
      obj(V + i, 0, b) = CW[(i * 4) * S_ + b], obj(V + i, 1, b) = CW[(i * 4 + 1) * S_ + b];
    }
    // success, the other terms of the team reward, the end of the episode
    bool all_arrived = true, left = false;
    for (int64_t i = 0; i < n; ++i) {
      all_arrived = all_arrived && nb(A, i, b) > 0.0f;
      const float x = obj(i, 0, b), y = obj(i, 1, b);
      left = left || (nb(ACT, i, b) > 0.0f && (x < 0.0f || y < 0.0f || x > r_.arena_w || y > r_.arena_l));
    }
    st.success = all_arrived && !st.hit;
    team = team + r_.r_collide * (st.hit ? 1.0f : 0.0f);
    team = team + r_.r_target * (st.success ? 1.0f : 0.0f);
    if (r_.absorbing) team = team + (st.success ? 1.0f : 0.0f) * static_cast<float>(r_.max_steps - stp);
    if (r_.r_exit != 0.0f) team = team + r_.r_exit * (left ? 1.0f : 0.0f);
    bool ended = stp >= r_.max_steps;
    bool term = st.hit || st.success;
    if (r_.timeout_terminates) term = term || ended;
    ended = ended || left;
    if (r_.exit_terminates) term = term || left;
    st.terminated = term, st.truncated = ended && !term;
    st.team = team;
    st.min_uu = std::isinf(min_uu) ? r_.no_pair : std::sqrt(min_uu);
    st.min_uo = std::isinf(min_uo) ? r_.no_pair : std::sqrt(min_uo);
    return st;
  }

  // observation, visibility and state of environment b, into the output rows `obs`, `vis`, `state`,
  // from the pair table in `s` (positions relative to each ego, displacements relative to the ego's)
  // and the workspace
  void observe_one(int64_t b, const Scratch& s, int64_t stp, float* obs, bool* vis, float* state) const {
    const int64_t n = r_.n, m = r_.m, V = r_.n + r_.m, K = V - 1;
    float *HU = heading_unit(), *ACT = active(), *CW = current_wp(), *P = present();
    for (int64_t i = 0; i < n; ++i) {
      const float hx = HU[(i * 2) * S_ + b], hy = HU[(i * 2 + 1) * S_ + b], act = nb(ACT, i, b);
      const float px = obj(i, 0, b) * r_.inv_w, py = obj(i, 1, b) * r_.inv_l;
      const float vx = hx * act, vy = hy * act;
      const float tx = obj(V + i, 0, b) * r_.inv_w, ty = obj(V + i, 1, b) * r_.inv_l;
      float* row = obs + i * V * 8;
      row[0] = px, row[1] = py, row[2] = vx, row[3] = vy, row[4] = tx - px, row[5] = ty - py;
      row[6] = CW[(i * 4 + 2) * S_ + b], row[7] = CW[(i * 4 + 3) * S_ + b];
      vis[i * V] = true;
      state[2 * i] = px, state[2 * i + 1] = py;
      state[2 * n + 2 * i] = vx, state[2 * n + 2 * i + 1] = vy;
      state[4 * n + 2 * i] = tx, state[4 * n + 2 * i + 1] = ty;
      const float dxi = obj(i, 2, b), dyi = obj(i, 3, b);
      for (int64_t c = 0; c < K; ++c) {
        const int64_t p = i * V + c, j = columns_[p];
        const float rx = s.rx[p], ry = s.ry[p];
        const float d2 = rx * rx + ry * ry;
        bool seen = d2 <= r_.range2;
        if (r_.use_fov) seen = seen && (rx * hx + ry * hy >= std::sqrt(d2) * r_.cos_half_fov);
        seen = seen && nb(P, j, b) > 0.0f;
        const float pw = seen ? r_.inv_range : 0.0f, vw = seen ? r_.inv_speed_dt : 0.0f;
        float* o = row + (c + 1) * 8;
        o[0] = rx * pw, o[1] = ry * pw, o[2] = (s.mx[p] + dxi) * vw, o[3] = (s.my[p] + dyi) * vw;
        o[4] = o[5] = o[6] = o[7] = 0.0f;
        vis[i * V + c + 1] = seen;
      }
    }
    for (int64_t k = 0; k < m; ++k) {
      state[6 * n + 2 * k] = obj(n + k, 0, b) * r_.inv_w, state[6 * n + 2 * k + 1] = obj(n + k, 1, b) * r_.inv_l;
    }
    const float* ST = ws_state();
    for (int64_t k = 6 * n + 2 * m; k < 6 * n + 4 * m; ++k) state[k] = ST[k * S_ + b];
    if (r_.observe_time) state[6 * n + 4 * m] = static_cast<float>(stp) * r_.minus_inv_max_steps + 1.0f;
  }

  Rules r_{};
  std::vector<torch::Tensor> ws_;
  std::vector<float*> ptr_;
  int64_t* wp_index_ = nullptr;
  int64_t B_ = 0, S_ = 0;  // environments, and the distance between a table's rows
  std::vector<int64_t> columns_;
};

// New episodes start in a few environments at a time: their columns of some twenty workspace tables
// (and rows of the running metrics) are written. Per table, index_copy_ / index_fill_ cost a few µs of
// dispatch for a few hundred numbers; these write them all in one call, with the same values.

// Calls `body(dst_offset, src_offset)` for every position of the dimensions of `dst` other than `dim`
// (in elements; `src`, if given, has the same sizes there).
template <class F>
void for_each_outer(const torch::Tensor& dst, const torch::Tensor* src, int64_t dim, F body) {
  const int64_t d = dst.dim();
  int64_t outer = 1;
  for (int64_t j = 0; j < d; ++j)
    if (j != dim) outer *= dst.size(j);
  std::vector<int64_t> pos(d, 0);
  for (int64_t o = 0; o < outer; ++o) {
    int64_t a = 0, b = 0;
    for (int64_t j = 0; j < d; ++j) {
      a += pos[j] * dst.stride(j);
      if (src != nullptr) b += pos[j] * src->stride(j);
    }
    body(a, b);
    for (int64_t j = d - 1; j >= 0; --j) {
      if (j == dim) continue;
      if (++pos[j] < dst.size(j)) break;
      pos[j] = 0;
    }
  }
}

int64_t checked_dim(const torch::Tensor& t, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu() && t.dim() > 0, "put_columns: CPU tensors with a batch dimension expected");
  return dim < 0 ? dim + t.dim() : dim;
}

torch::Tensor checked_index(const torch::Tensor& idx) {
  TORCH_CHECK(idx.device().is_cpu() && idx.dim() == 1, "put_columns: idx must be a 1-d CPU index tensor");
  return idx.to(torch::kInt64).contiguous();
}

// dst.index_copy_(dim, idx, src) for each pair (src[k] holds the values of environment idx[k]).
void put_columns(const std::vector<torch::Tensor>& dsts, const std::vector<torch::Tensor>& srcs,
                 const torch::Tensor& idx, int64_t dim) {
  TORCH_CHECK(dsts.size() == srcs.size(), "put_columns: as many sources as destinations expected");
  const torch::Tensor rows = checked_index(idx);
  const int64_t k = rows.numel(), *row = rows.data_ptr<int64_t>();
  for (size_t i = 0; i < dsts.size(); ++i) {
    const torch::Tensor &dst = dsts[i], &src = srcs[i];
    const int64_t d = checked_dim(dst, dim);
    TORCH_CHECK(src.dim() == dst.dim() && src.scalar_type() == dst.scalar_type() && src.size(d) == k,
                "put_columns: a source's dtype or shape does not match its destination");
    for (int64_t j = 0; j < dst.dim(); ++j)
      TORCH_CHECK(j == d || src.size(j) == dst.size(j), "put_columns: a source's shape does not match");
    for (int64_t c = 0; c < k; ++c)
      TORCH_CHECK(row[c] >= 0 && row[c] < dst.size(d), "put_columns: environment index out of range");
    const int64_t ds = dst.stride(d), ss = src.stride(d);
    AT_DISPATCH_ALL_TYPES_AND(at::ScalarType::Bool, dst.scalar_type(), "put_columns", [&] {
      scalar_t* out = dst.data_ptr<scalar_t>();
      const scalar_t* in = src.data_ptr<scalar_t>();
      for_each_outer(dst, &src, d, [&](int64_t a, int64_t b) {
        for (int64_t c = 0; c < k; ++c) out[a + row[c] * ds] = in[b + c * ss];
      });
    });
  }
}

// The rows idx of the sources ([B, ...], each row contiguous, at any stride between rows), packed: row c
// of the result holds environment idx[c]'s rows of every source, one after the other ([k, W] bytes, W
// the sum of the sources' row sizes).
torch::Tensor pack_rows(const std::vector<torch::Tensor>& srcs, const torch::Tensor& idx) {
  const torch::Tensor rows = checked_index(idx);
  const int64_t k = rows.numel(), *row = rows.data_ptr<int64_t>();
  struct Src {
    const char* ptr;
    int64_t stride, bytes;
  };
  std::vector<Src> in;
  int64_t width = 0;
  for (const torch::Tensor& src : srcs) {
    TORCH_CHECK(src.device().is_cpu() && src.dim() > 0, "pack_rows: CPU tensors with a batch dimension expected");
    int64_t elems = 1;
    for (int64_t j = src.dim() - 1; j >= 1; --j) {
      TORCH_CHECK(src.stride(j) == elems, "pack_rows: each row of a source must be contiguous");
      elems *= src.size(j);
    }
    for (int64_t c = 0; c < k; ++c)
      TORCH_CHECK(row[c] >= 0 && row[c] < src.size(0), "pack_rows: environment index out of range");
    in.push_back(Src{static_cast<const char*>(src.data_ptr()), src.stride(0) * src.element_size(),
                     elems * src.element_size()});
    width += elems * src.element_size();
  }
  torch::Tensor out = torch::empty({k, width}, torch::kUInt8);
  char* o = reinterpret_cast<char*>(out.data_ptr<uint8_t>());
  for (int64_t c = 0; c < k; ++c)
    for (const Src& r : in) {
      copy_row(o, r.ptr + row[c] * r.stride, r.bytes);
      o += r.bytes;
    }
  return out;
}

// dst.index_fill_(dim, idx, value) for each pair.
void fill_columns(const std::vector<torch::Tensor>& dsts, const std::vector<double>& values,
                  const torch::Tensor& idx, int64_t dim) {
  TORCH_CHECK(dsts.size() == values.size(), "fill_columns: as many values as destinations expected");
  const torch::Tensor rows = checked_index(idx);
  const int64_t k = rows.numel(), *row = rows.data_ptr<int64_t>();
  for (size_t i = 0; i < dsts.size(); ++i) {
    const torch::Tensor& dst = dsts[i];
    const int64_t d = checked_dim(dst, dim);
    for (int64_t c = 0; c < k; ++c)
      TORCH_CHECK(row[c] >= 0 && row[c] < dst.size(d), "fill_columns: environment index out of range");
    const int64_t ds = dst.stride(d);
    AT_DISPATCH_ALL_TYPES_AND(at::ScalarType::Bool, dst.scalar_type(), "fill_columns", [&] {
      scalar_t* out = dst.data_ptr<scalar_t>();
      const scalar_t value = static_cast<scalar_t>(values[i]);
      for_each_outer(dst, nullptr, d, [&](int64_t a, int64_t) {
        for (int64_t c = 0; c < k; ++c) out[a + row[c] * ds] = value;
      });
    });
  }
}


// a row to put at position `k` of a run instead of the source's: (k, its bytes)
using Patch = std::pair<int64_t, const char*>;


#if defined(__SSE2__)
// `len` bytes from `buf` to `dst`: non-temporal stores on the whole 64-byte lines, regular ones at the two ends
inline void stream_out(char* dst, const char* buf, int64_t len) {
  const int64_t head = std::min<int64_t>(len, (64 - (reinterpret_cast<uintptr_t>(dst) & 63)) & 63);
  std::memcpy(dst, buf, head);
  int64_t i = head;
  for (; i + 64 <= len; i += 64) {
    const __m128i* in = reinterpret_cast<const __m128i*>(buf + i);
    __m128i* out = reinterpret_cast<__m128i*>(dst + i);
    _mm_stream_si128(out, _mm_loadu_si128(in));
    _mm_stream_si128(out + 1, _mm_loadu_si128(in + 1));
    _mm_stream_si128(out + 2, _mm_loadu_si128(in + 2));
    _mm_stream_si128(out + 3, _mm_loadu_si128(in + 3));
  }
  std::memcpy(dst + i, buf + i, len - i);
}
#endif

// `count` rows of `bytes` each, `src_stride` apart, into one contiguous run at dst with the `patches` in place
// of their rows, and the first `count2` of them, unpatched, into one at dst2 (where given). Runs of 256 bytes
// and more are gathered once into a buffer in the L1 cache and written from there with non-temporal stores
// (stream_out): a rollout's result is not read again while it is written, so its lines are neither fetched
// before being overwritten (as plain stores do) nor left to push the stage out of the cache. (Streamed row by
// row instead, every 480-byte row would end in partial lines: slower than plain stores.)
inline void put_runs(char* dst, char* dst2, const char* src, int64_t count, int64_t count2, int64_t src_stride,
                     int64_t bytes, const std::vector<Patch>& patches) {
#if defined(__SSE2__)
  alignas(64) static thread_local char bounce[16384];
  const int64_t per_pass = static_cast<int64_t>(sizeof(bounce)) / bytes;
  if (count * bytes >= 256 && bytes >= 16 && per_pass > 0) {
    for (int64_t k0 = 0; k0 < count; k0 += per_pass) {
      const int64_t rows = std::min(per_pass, count - k0);
      for (int64_t k = 0; k < rows; ++k) std::memcpy(bounce + k * bytes, src + (k0 + k) * src_stride, bytes);
      const int64_t rows2 = dst2 == nullptr ? 0 : std::max<int64_t>(0, std::min(rows, count2 - k0));
      if (rows2 > 0) stream_out(dst2 + k0 * bytes, bounce, rows2 * bytes);
      for (const Patch& p : patches)
        if (p.first >= k0 && p.first < k0 + rows) std::memcpy(bounce + (p.first - k0) * bytes, p.second, bytes);
      stream_out(dst + k0 * bytes, bounce, rows * bytes);
    }
    return;
  }
#endif
  copy_rows_plain(dst, src, count, src_stride, bytes);
  if (dst2 != nullptr && count2 > 0) copy_rows_plain(dst2, src, std::min(count, count2), src_stride, bytes);
  for (const Patch& p : patches) copy_row(dst + p.first * bytes, p.second, bytes);
}

// Where dst[:, t0] starts, for a source of rows of `row` elements: dst [B, T, ...], its rows (b, t)
// contiguous and adjacent in t, holding `count` steps from t0 on.
char* steps_at(const torch::Tensor& dst, const torch::Tensor& src, int64_t t0, int64_t count) {
  TORCH_CHECK(dst.device().is_cpu() && dst.dim() == src.dim() && dst.scalar_type() == src.scalar_type() &&
                  dst.size(0) == src.size(1),
              "put_steps: a [B, T, ...] destination of the source's dtype and batch expected");
  int64_t row = 1;
  for (int64_t j = dst.dim() - 1; j >= 2; --j) {
    TORCH_CHECK(dst.size(j) == src.size(j) && dst.stride(j) == row, "put_steps: a destination's rows must be "
                "contiguous and shaped as the source's");
    row *= dst.size(j);
  }
  TORCH_CHECK((dst.size(1) == 1 || dst.stride(1) == row) && t0 >= 0 && t0 + count <= dst.size(1),
              "put_steps: the destination must be [B, T, ...] with T >= t0 + K, its steps adjacent");
  return static_cast<char*>(dst.data_ptr()) + t0 * row * dst.element_size();
}

// dst[:, t0 + k] = src[k] for k < K, and where also[i] is given also[i][:, also_t0 + k] = src[k] for the
// steps it holds (k < min(K, T - also_t0)): src [K, B, ...] contiguous (K steps of a batch, written
// time-major, one contiguous row per environment and step), the destinations [B, T, ...] (a rollout's
// result, at any stride between environments). Each environment's K rows of a key become one contiguous run
// of each destination, so the result's memory is written in runs of K rows instead of one row per step T
// rows apart (torch's strided copy_ pays a loop per row, several times this); the source rows, read once,
// go to both destinations. Then, in dst only, the kept rows: entry e puts row c of kept_rows[e] (rows
// packed by pack_rows, key i at byte kept_offsets[i], -1 for none) into dst[kept_idx[e][c], kept_steps[e]]
// (in the entries' order): written while the environment's run is in the cache.
void put_steps(const std::vector<torch::Tensor>& dsts, const std::vector<torch::Tensor>& srcs, int64_t t0,
               const std::vector<c10::optional<torch::Tensor>>& also, int64_t also_t0,
               const std::vector<int64_t>& kept_steps, const std::vector<torch::Tensor>& kept_idx,
               const std::vector<torch::Tensor>& kept_rows, const std::vector<int64_t>& kept_offsets) {
  TORCH_CHECK(dsts.size() == srcs.size() && (also.empty() || also.size() == srcs.size()),
              "put_steps: as many sources as destinations expected");
  const size_t E = kept_steps.size();
  TORCH_CHECK(kept_idx.size() == E && kept_rows.size() == E && (E == 0 || kept_offsets.size() == srcs.size()),
              "put_steps: a step, rows and their values for each kept entry, an offset for each key");
  std::vector<torch::Tensor> idx(E);
  std::vector<const int64_t*> rows(E);  // per entry: its rows, how many, its packed values and their width
  std::vector<int64_t> count(E), width(E);
  std::vector<const char*> values(E);
  for (size_t e = 0; e < E; ++e) {
    idx[e] = checked_index(kept_idx[e]);
    rows[e] = idx[e].data_ptr<int64_t>(), count[e] = idx[e].numel();
    TORCH_CHECK(kept_rows[e].scalar_type() == torch::kUInt8 && kept_rows[e].is_contiguous() &&
                    kept_rows[e].dim() == 2 && kept_rows[e].size(0) == count[e],
                "put_steps: kept rows must be packed [k, W] bytes");
    values[e] = reinterpret_cast<const char*>(kept_rows[e].data_ptr<uint8_t>()), width[e] = kept_rows[e].size(1);
  }
  // the kept rows by environment (entries in their order): first[b] .. first[b + 1] index `kept`
  const int64_t B = srcs.empty() ? 0 : srcs[0].size(1);
  std::vector<int64_t> first(B + 1, 0);
  std::vector<std::pair<int64_t, int64_t>> kept;  // (entry, row in it)
  for (size_t e = 0; e < E; ++e)
    for (int64_t c = 0; c < count[e]; ++c) {
      TORCH_CHECK(rows[e][c] >= 0 && rows[e][c] < B, "put_steps: kept row out of range");
      ++first[rows[e][c] + 1];
    }
  for (int64_t b = 0; b < B; ++b) first[b + 1] += first[b];
  kept.resize(first[B]);
  {
    std::vector<int64_t> fill(first.begin(), first.end() - 1);
    for (size_t e = 0; e < E; ++e)
      for (int64_t c = 0; c < count[e]; ++c) kept[fill[rows[e][c]]++] = {static_cast<int64_t>(e), c};
  }
  for (size_t i = 0; i < dsts.size(); ++i) {
    const torch::Tensor& src = srcs[i];
    TORCH_CHECK(src.device().is_cpu() && src.is_contiguous() && src.dim() >= 2,
                "put_steps: a contiguous [K, B, ...] source expected");
    TORCH_CHECK(src.size(1) == B, "put_steps: sources of one batch expected");
    const int64_t K = src.size(0), bytes = src[0][0].numel() * src.element_size();
    char* out = steps_at(dsts[i], src, t0, K);
    const int64_t stride = dsts[i].stride(0) * dsts[i].element_size();
    char* out2 = nullptr;
    int64_t K2 = 0, stride2 = 0;
    if (!also.empty() && also[i].has_value()) {
      K2 = std::max<int64_t>(0, std::min(K, also[i]->size(1) - also_t0));
      out2 = steps_at(*also[i], src, also_t0, K2);
      stride2 = also[i]->stride(0) * also[i]->element_size();
    }
    const int64_t offset = E ? kept_offsets[i] : -1;
    for (size_t e = 0; e < E && offset >= 0; ++e)
      TORCH_CHECK(kept_steps[e] >= t0 && kept_steps[e] < t0 + K && offset + bytes <= width[e],
                  "put_steps: a kept entry outside the steps or the packed rows");
    const char* in = static_cast<const char*>(src.data_ptr());
    std::vector<Patch> patches;
    for (int64_t b = 0; b < B; ++b) {
      patches.clear();
      for (int64_t p = offset < 0 ? 0 : first[b]; offset >= 0 && p < first[b + 1]; ++p) {
        const int64_t e = kept[p].first, c = kept[p].second;
        patches.emplace_back(kept_steps[e] - t0, values[e] + c * width[e] + offset);
      }
      put_runs(out + b * stride, out2 == nullptr ? nullptr : out2 + b * stride2, in + b * bytes, K, K2, B * bytes,
               bytes, patches);
    }
  }
#if defined(__SSE2__)
  _mm_sfence();  // the streamed stores ordered before anything that reads the result
#endif
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("put_columns", &put_columns, pybind11::arg("dsts"), pybind11::arg("srcs"), pybind11::arg("idx"),
        pybind11::arg("dim"));
  m.def("put_steps", &put_steps, pybind11::arg("dsts"), pybind11::arg("srcs"), pybind11::arg("t0"),
        pybind11::arg("also") = std::vector<c10::optional<torch::Tensor>>{}, pybind11::arg("also_t0") = 0,
        pybind11::arg("kept_steps") = std::vector<int64_t>{}, pybind11::arg("kept_idx") = std::vector<torch::Tensor>{},
        pybind11::arg("kept_rows") = std::vector<torch::Tensor>{}, pybind11::arg("kept_offsets") = std::vector<int64_t>{});
  m.def("pack_rows", &pack_rows, pybind11::arg("srcs"), pybind11::arg("idx"));
  m.def("fill_columns", &fill_columns, pybind11::arg("dsts"), pybind11::arg("values"), pybind11::arg("idx"),
        pybind11::arg("dim"));
  pybind11::class_<Kernel>(m, "Kernel")
      .def(pybind11::init<std::vector<int64_t>, std::vector<double>, std::vector<torch::Tensor>>())
      .def("step", &Kernel::step)
      .def("step_into", &Kernel::step_into, pybind11::arg("action"), pybind11::arg("metric"), pybind11::arg("outs"),
           pybind11::arg("finished") = pybind11::none())
      .def("observe_into", &Kernel::observe_into, pybind11::arg("steps"), pybind11::arg("idx"), pybind11::arg("outs"),
           pybind11::arg("compact") = false)
      .def("observe", &Kernel::observe, pybind11::arg("steps"), pybind11::arg("idx") = pybind11::none(),
           pybind11::arg("compact") = false);
}
