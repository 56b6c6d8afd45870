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
#include <limits>
#include <vector>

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
    for (auto& t : ws_) TORCH_CHECK(t.is_contiguous() && t.device().is_cpu(), "native kernel: workspace must be contiguous CPU");
    B_ = ws_[0].size(-1);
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
    const int64_t B = B_, n = r_.n, V = r_.n + r_.m;
    TORCH_CHECK(action.dtype() == torch::kFloat32 && action.is_contiguous() && action.numel() == B * n,
                "native kernel: action must be a contiguous float32 [B, n]");
    auto fo = torch::TensorOptions().dtype(torch::kFloat32);
    auto bo = torch::TensorOptions().dtype(torch::kBool);
    auto obs = torch::empty({B, n, V, 4, 2}, fo), state = torch::empty({B, r_.S}, fo);
    auto visible = torch::empty({B, n, V}, bo);
    auto done = torch::empty({B, 1}, bo), terminated = torch::empty({B, 1}, bo), truncated = torch::empty({B, 1}, bo);
    auto r_i = torch::empty({B, n, 1}, fo), reward = torch::empty({B, n, 1}, fo);
    auto min_uo = torch::empty({B}, fo), min_uu = torch::empty({B}, fo);
    auto collision = torch::empty({B}, bo), success = torch::empty({B}, bo);
    auto path = torch::empty({B, n}, fo), energy = torch::empty({B, n}, fo), ep_reward = torch::empty({B}, fo);
    auto steps = torch::empty({B}, torch::TensorOptions().dtype(torch::kInt64));
    for (const auto& t : metric) TORCH_CHECK(t.is_contiguous(), "native kernel: metrics must be contiguous");
    const float* act = action.data_ptr<float>();
    const float *m_uo = metric[0].data_ptr<float>(), *m_uu = metric[1].data_ptr<float>();
    const bool *m_coll = metric[2].data_ptr<bool>(), *m_succ = metric[3].data_ptr<bool>();
    const float *m_path = metric[4].data_ptr<float>(), *m_energy = metric[5].data_ptr<float>();
    const float* m_ep = metric[6].data_ptr<float>();
    const int64_t* m_steps = metric[7].data_ptr<int64_t>();
    Out out{obs.data_ptr<float>(), visible.data_ptr<bool>(), state.data_ptr<float>()};
    bool *o_done = done.data_ptr<bool>(), *o_term = terminated.data_ptr<bool>(), *o_trunc = truncated.data_ptr<bool>();
    float *o_ri = r_i.data_ptr<float>(), *o_rew = reward.data_ptr<float>();
    float *o_uo = min_uo.data_ptr<float>(), *o_uu = min_uu.data_ptr<float>();
    bool *o_coll = collision.data_ptr<bool>(), *o_succ = success.data_ptr<bool>();
    float *o_path = path.data_ptr<float>(), *o_energy = energy.data_ptr<float>(), *o_ep = ep_reward.data_ptr<float>();
    int64_t* o_steps = steps.data_ptr<int64_t>();
    at::parallel_for(0, B, 64, [&](int64_t begin, int64_t end) {
      Scratch s(n, V);
      for (int64_t b = begin; b < end; ++b) {
        const int64_t stp = m_steps[b] + 1;
        Step st = step_one(b, act + b * n, s, stp, m_path + b * n, m_energy + b * n, o_path + b * n,
                           o_energy + b * n);
        float team = st.team;
        for (int64_t i = 0; i < n; ++i) {
          o_ri[b * n + i] = s.r[i];
          o_rew[b * n + i] = team;
        }
        o_done[b] = st.terminated || st.truncated, o_term[b] = st.terminated, o_trunc[b] = st.truncated;
        o_uo[b] = std::min(m_uo[b], st.min_uo), o_uu[b] = std::min(m_uu[b], st.min_uu);
        o_coll[b] = m_coll[b] || st.hit, o_succ[b] = m_succ[b] || st.success;
        o_ep[b] = m_ep[b] + team;
        o_steps[b] = stp;
        observe_one(b, s, stp, out, b);
      }
    });
    return {obs, visible, state, done, terminated, truncated, r_i, reward,
            min_uo, min_uu, collision, success, path, energy, ep_reward, steps};
  }

  // The observation of the current state (observation, visible, state) of every environment, or of
  // the environments `idx` (int64): in their rows of B (the other rows zero), or with `compact` in
  // k = len(idx) rows. Sets the observed environments' headings' unit vectors and the UAVs'
  // displacements over a step at them, as the batched kernel's prepare_observation does.
  std::vector<torch::Tensor> observe(const torch::Tensor& steps, const c10::optional<torch::Tensor>& idx,
                                     bool compact) {
    const int64_t B = B_, n = r_.n, V = r_.n + r_.m;
    auto fo = torch::TensorOptions().dtype(torch::kFloat32);
    auto bo = torch::TensorOptions().dtype(torch::kBool);
    const bool all = !idx.has_value();
    TORCH_CHECK(steps.dtype() == torch::kInt64 && steps.is_contiguous(), "native kernel: steps must be int64 [B]");
    torch::Tensor rows;
    if (!all) rows = idx->to(torch::kInt64).contiguous();
    const int64_t count = all ? B : rows.numel();
    const int64_t* row = all ? nullptr : rows.data_ptr<int64_t>();
    const bool dense = all || compact;  // every output row gets written
    const int64_t R = all ? B : (compact ? count : B);
    auto obs = dense ? torch::empty({R, n, V, 4, 2}, fo) : torch::zeros({R, n, V, 4, 2}, fo);
    auto visible = dense ? torch::empty({R, n, V}, bo) : torch::zeros({R, n, V}, bo);
    auto state = dense ? torch::empty({R, r_.S}, fo) : torch::zeros({R, r_.S}, fo);
    const int64_t* stp = steps.data_ptr<int64_t>();
    Out out{obs.data_ptr<float>(), visible.data_ptr<bool>(), state.data_ptr<float>()};
    at::parallel_for(0, count, 64, [&](int64_t begin, int64_t end) {
      Scratch s(n, V);
      for (int64_t k = begin; k < end; ++k) {
        const int64_t b = all ? k : row[k];
        TORCH_CHECK(b >= 0 && b < B, "native kernel: environment index out of range");
        headings_one(b);
        pairs_one(b, s);
        observe_one(b, s, stp[b], out, compact ? k : b);
      }
    });
    return {obs, visible, state};
  }

 private:
  struct Out {
    float* obs;
    bool* visible;
    float* state;
  };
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

  float& obj(int64_t row, int64_t ch, int64_t b) const { return objects()[(row * 4 + ch) * B_ + b]; }
  float& nb(float* t, int64_t i, int64_t b) const { return t[i * B_ + b]; }

  // heading_unit and the UAVs' displacements at the current headings (prepare_headings)
  void headings_one(int64_t b) const {
    float *H = heading(), *HU = heading_unit(), *SL = step_length();
    for (int64_t i = 0; i < r_.n; ++i) {
      const float hp = nb(H, i, b);
      const float hx = std::cos(hp - r_.pi), hy = std::cos(hp - r_.three_half_pi);
      HU[(i * 2) * B_ + b] = hx, HU[(i * 2 + 1) * B_ + b] = hy;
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
      const float hx = HU[(i * 2) * B_ + b], hy = HU[(i * 2 + 1) * B_ + b];
      float ri;
      if (r_.reward_to_target) {
        const float tx = s.to_tx[i], ty = s.to_ty[i];
        const float norm = std::max(std::sqrt(tx * tx + ty * ty), 1e-6f);
        const float dot = tx * hx + ty * hy;
        ri = dot / norm;
      } else {
        ri = hx * CW[(i * 4 + 2) * B_ + b] + hy * CW[(i * 4 + 3) * B_ + b];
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
      const float past = s.rx[p] * CW[(i * 4 + 2) * B_ + b] + s.ry[p] * CW[(i * 4 + 3) * B_ + b];
      s.reached[i] = nb(ACT, i, b) > 0.0f && (near || (past <= 0.0f && nb(WNL, i, b) > 0.0f));
    }
    for (int64_t row = 0; row < V + n; ++row) {  // move
      obj(row, 0, b) += obj(row, 2, b);
      obj(row, 1, b) += obj(row, 3, b);
    }
    for (int64_t i = 0; i < n; ++i) {
      if (!s.reached[i]) continue;
      if (nb(WNL, i, b) > 0.0f) {
        WPI[i * B_ + b] += 1;
      } else {  // the final target: the UAV hovers and leaves the checks
        nb(A, i, b) = 1.0f, nb(ACT, i, b) = 0.0f, nb(TS, i, b) = 0.0f, nb(SL, i, b) = 0.0f;
        nb(P, i, b) = 0.0f, nb(PP, i, b) = kInf;
      }
      const int64_t w = WPI[i * B_ + b];
      nb(WNL, i, b) = w < r_.W - 1 ? 1.0f : 0.0f;
      for (int64_t ch = 0; ch < 4; ++ch) CW[(i * 4 + ch) * B_ + b] = waypoints()[((i * r_.W + w) * 4 + ch) * B_ + b];
      obj(V + i, 0, b) = CW[(i * 4) * B_ + b], obj(V + i, 1, b) = CW[(i * 4 + 1) * B_ + b];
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

  // observation, visibility and state of environment b, into output row `dst`, from the pair table
  // in `s` (positions relative to each ego, displacements relative to the ego's) and the workspace
  void observe_one(int64_t b, const Scratch& s, int64_t stp, const Out& out, int64_t dst) const {
    const int64_t n = r_.n, m = r_.m, V = r_.n + r_.m, K = V - 1, S = r_.S;
    float *HU = heading_unit(), *ACT = active(), *CW = current_wp(), *P = present();
    float* obs = out.obs + dst * n * V * 8;
    bool* vis = out.visible + dst * n * V;
    float* state = out.state + dst * S;
    for (int64_t i = 0; i < n; ++i) {
      const float hx = HU[(i * 2) * B_ + b], hy = HU[(i * 2 + 1) * B_ + b], act = nb(ACT, i, b);
      const float px = obj(i, 0, b) * r_.inv_w, py = obj(i, 1, b) * r_.inv_l;
      const float vx = hx * act, vy = hy * act;
      const float tx = obj(V + i, 0, b) * r_.inv_w, ty = obj(V + i, 1, b) * r_.inv_l;
      float* row = obs + i * V * 8;
      row[0] = px, row[1] = py, row[2] = vx, row[3] = vy, row[4] = tx - px, row[5] = ty - py;
      row[6] = CW[(i * 4 + 2) * B_ + b], row[7] = CW[(i * 4 + 3) * B_ + b];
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
    for (int64_t k = 6 * n + 2 * m; k < 6 * n + 4 * m; ++k) state[k] = ST[k * B_ + b];
    if (r_.observe_time) state[6 * n + 4 * m] = static_cast<float>(stp) * r_.minus_inv_max_steps + 1.0f;
  }

  Rules r_{};
  std::vector<torch::Tensor> ws_;
  std::vector<float*> ptr_;
  int64_t* wp_index_ = nullptr;
  int64_t B_ = 0;
  std::vector<int64_t> columns_;
};

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  pybind11::class_<Kernel>(m, "Kernel")
      .def(pybind11::init<std::vector<int64_t>, std::vector<double>, std::vector<torch::Tensor>>())
      .def("step", &Kernel::step)
      .def("observe", &Kernel::observe, pybind11::arg("steps"), pybind11::arg("idx") = pybind11::none(),
           pybind11::arg("compact") = false);
}
