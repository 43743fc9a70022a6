// One NAF gradient update in C++ (ATen): the gradients of naf_agent_node/objective.py (the
// readable specification) computed by hand, the non-finite guard and the fused Adam step of
// optimiser.py; test_naf_kernel.py checks it against the specification under autograd.
//
// Why it exists: an update is ~450 small torch ops; from Python each costs ~3-6 us of
// interpreter and argument parsing, under the GIL. Here each costs ~1 us of dispatch, and the
// whole update runs with the GIL released, so a trainer can step the simulator on the other
// core meanwhile (naf_agent_node/train.py, pipeline).
//
// Built on first use by naf_agent_node/kernel.py (torch.utils.cpp_extension.load).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/core/GradMode.h>
#include <torch/csrc/utils/pybind.h>
#include <pybind11/stl.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <exception>
#include <limits>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

namespace py = pybind11;
using at::Tensor;
using TL = std::vector<Tensor>;

namespace {

// ReLU MLP, linear output; hs (if given) collects each layer's input for the backward.
Tensor mlp(const Tensor& x0, const TL& ws, const TL& bs, TL* hs) {
  Tensor x = x0;
  const size_t n = ws.size();
  for (size_t i = 0; i + 1 < n; ++i) {
    if (hs) hs->push_back(x);
    x = at::relu(at::addmm(bs[i], x, ws[i]));
  }
  if (hs) hs->push_back(x);
  return at::addmm(bs[n - 1], x, ws[n - 1]);
}

// Weight and bias gradients of a ReLU MLP from its layer inputs hs and the output's gradient
// dout; rows >= 0: from the first rows only (the rest only carry a gradient to the input);
// din (if given): the gradient wrt the input.
void mlp_grads(const TL& hs, const TL& ws, const Tensor& dout, int64_t rows, TL& gw, TL& gb,
               Tensor* din) {
  const int64_t n = static_cast<int64_t>(ws.size());
  gw.assign(n, Tensor());
  gb.assign(n, Tensor());
  Tensor dz = dout;
  for (int64_t i = n - 1; i >= 0; --i) {
    Tensor h = rows < 0 ? hs[i] : hs[i].narrow(0, 0, rows);
    Tensor g = rows < 0 ? dz : dz.narrow(0, 0, rows);
    gw[i] = at::mm(h.t(), g);
    gb[i] = g.sum(0);
    if (i || din) {
      dz = at::mm(dz, ws[i].t());
      if (i) dz = at::threshold_backward(dz, hs[i], 0);
    }
  }
  if (din) *din = dz;
}

template <typename T>
T get(const py::dict& d, const char* key) {
  if (!d.contains(key)) throw std::invalid_argument(std::string("naf kernel: missing option ") + key);
  return d[key].cast<T>();
}

}  // namespace

class UpdateKernel {
 public:
  // params: mu's weights, mu's biases, vl's weights, vl's biases, model's weights, biases
  // (net.parameters() order; layer counts in layers = {mu, vl, model}); target_v: the target
  // net's V block (weights then biases, views). See kernel.UpdateState.
  UpdateKernel(const py::dict& opt, TL params, TL exp_avgs, TL exp_avg_sqs, Tensor step,
               std::vector<int64_t> layers, std::vector<int64_t> masked_idx, TL masks,
               TL target_v, Tensor buffer, Tensor bc_buffer, TL helpers)
      : params_(std::move(params)), exp_avgs_(std::move(exp_avgs)),
        exp_avg_sqs_(std::move(exp_avg_sqs)), step_(std::move(step)),
        masked_idx_(std::move(masked_idx)), masks_(std::move(masks)),
        buffer_(std::move(buffer)), bc_buffer_(std::move(bc_buffer)) {
    d_ = get<int64_t>(opt, "obs_dim");
    n_ = get<int64_t>(opt, "act_dim");
    gamma_ = get<double>(opt, "gamma");
    mu_slope_ = get<double>(opt, "mu_slope");
    softplus_ = get<std::string>(opt, "l_diag") == "softplus";
    l_diag_eps_ = get<double>(opt, "l_diag_eps");
    unit_bounds_ = get<bool>(opt, "unit_bounds");
    hindsight_bc_ = get<double>(opt, "hindsight_bc");
    hindsight_model_ = get<double>(opt, "hindsight_model");
    adam_eps_ = get<double>(opt, "adam_eps");
    beta1_ = get<double>(opt, "beta1");
    beta2_ = get<double>(opt, "beta2");
    num_threads_ = get<int64_t>(opt, "num_threads");
    flush_denormal_ = get<bool>(opt, "flush_denormal");
    if (layers.size() != 3) throw std::invalid_argument("naf kernel: layers = {mu, vl, model}");
    const int64_t nm = layers[0], nv = layers[1], nf = layers[2];
    if (static_cast<int64_t>(params_.size()) != 2 * (nm + nv + nf))
      throw std::invalid_argument("naf kernel: parameter count does not match the layers");
    auto slice = [&](int64_t a, int64_t k) { return TL(params_.begin() + a, params_.begin() + a + k); };
    mu_w_ = slice(0, nm);
    mu_b_ = slice(nm, nm);
    vl_w_ = slice(2 * nm, nv);
    vl_b_ = slice(2 * nm + nv, nv);
    f_w_ = slice(2 * (nm + nv), nf);
    f_b_ = slice(2 * (nm + nv) + nf, nf);
    for (int64_t i = 0; i < nf; ++i) f_zero_.push_back(at::zeros_like(f_w_[i]));
    for (int64_t i = 0; i < nf; ++i) f_zero_.push_back(at::zeros_like(f_b_[i]));
    const size_t nt = target_v.size() / 2;
    tv_w_ = TL(target_v.begin(), target_v.begin() + nt);
    tv_b_ = TL(target_v.begin() + nt, target_v.end());
    if (helpers.size() != 7) throw std::invalid_argument("naf kernel: 7 helper tensors");
    rows_ = helpers[0];
    cols_ = helpers[1];
    scatter_ = helpers[2];
    rows_onehot_ = helpers[3];
    low_ = helpers[4];
    scale_ = helpers[5];
    landing_w_ = helpers[6];
    steps_ = TL(params_.size(), step_);
    found_ = at::zeros({1});
    one_ = at::ones({1});
  }

  // One update on the replay rows idx (and the pair rows bc_idx and the edge excitations
  // edge, if any). Returns {TD loss, mean q, non-finite flag, forward model's fit (nan
  // without it)}. Nothing is changed when the flag is set or the loss or q is not finite.
  std::vector<double> update(const Tensor& idx, const std::optional<Tensor>& bc_idx,
                             const std::optional<Tensor>& edge, double lr) {
    c10::AutoGradMode no_grad(false);
    TL grads;
    Tensor loss, q, model_fit;
    gradients_(idx, bc_idx, edge, grads, loss, q, model_fit);
    return apply_grads_(grads, loss, q, model_fit, lr);
  }

  // The loss gradients alone (parameters() order), the TD loss, q and the forward model's fit
  // (undefined without pairs): for tests against autograd. Changes nothing.
  std::tuple<TL, Tensor, Tensor, std::optional<Tensor>> gradients(
      const Tensor& idx, const std::optional<Tensor>& bc_idx, const std::optional<Tensor>& edge) {
    c10::AutoGradMode no_grad(false);
    TL grads;
    Tensor loss, q, model_fit;
    gradients_(idx, bc_idx, edge, grads, loss, q, model_fit);
    std::optional<Tensor> fit;
    if (model_fit.defined()) fit = model_fit;
    return {grads, loss, q, fit};
  }

  // start(): the same update on the kernel's own thread (a native thread: it never needs the
  // GIL, so the caller's Python runs on meanwhile); wait() returns its result (or rethrows its
  // error). One update at a time: start() while one is in flight is refused.
  //
  // The hand-over is a spin on an atomic, not a condition variable: a futex wake-up cost
  // ~60 us each way here (the woken thread is first scheduled on the waker's core). Between
  // updates the worker spins for up to kSpin, then sleeps on the condition variable (a
  // trainer that stops, checkpoints or evaluates does not keep a core busy).
  void start(const Tensor& idx, const std::optional<Tensor>& bc_idx,
             const std::optional<Tensor>& edge, double lr) {
    if (state_.load(std::memory_order_acquire) != kIdle)
      throw std::runtime_error("naf kernel: an update is already in flight");
    if (!worker_.joinable()) worker_ = std::thread([this] { loop_(); });
    job_ = Job{idx, bc_idx, edge, lr};
    state_.store(kPosted, std::memory_order_release);
    std::lock_guard<std::mutex> lk(mu_);  // wake the worker if it went to sleep
    if (sleeping_) cv_.notify_one();
  }

  std::vector<double> wait() {
    if (state_.load(std::memory_order_acquire) == kIdle)
      throw std::runtime_error("naf kernel: no update in flight");
    while (state_.load(std::memory_order_acquire) != kDone) pause_();
    std::vector<double> r = std::move(result_);
    std::exception_ptr e = error_;
    error_ = nullptr;
    job_.reset();
    state_.store(kIdle, std::memory_order_release);
    if (e) std::rethrow_exception(e);
    return r;
  }

  ~UpdateKernel() {
    {
      std::lock_guard<std::mutex> lk(mu_);
      stop_.store(true, std::memory_order_release);
      cv_.notify_all();
    }
    if (worker_.joinable()) worker_.join();
  }

 private:
  struct Job {
    Tensor idx;
    std::optional<Tensor> bc_idx, edge;
    double lr;
  };
  enum : int { kIdle = 0, kPosted = 1, kDone = 2 };
  static constexpr auto kSpin = std::chrono::milliseconds(2);

  static void pause_() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#else
    std::this_thread::yield();
#endif
  }

  void loop_() {
    // per-thread CPU state, as the agent sets it for the Python threads that update
    at::set_num_threads(static_cast<int>(num_threads_));
    if (flush_denormal_) at::globalContext().setFlushDenormal(true);
    while (true) {
      auto since = std::chrono::steady_clock::now();
      while (state_.load(std::memory_order_acquire) != kPosted) {
        if (stop_.load(std::memory_order_acquire)) return;
        if (std::chrono::steady_clock::now() - since < kSpin) {
          pause_();
          continue;
        }
        std::unique_lock<std::mutex> lk(mu_);
        sleeping_ = true;
        cv_.wait(lk, [this] {
          return stop_.load(std::memory_order_acquire) ||
                 state_.load(std::memory_order_acquire) == kPosted;
        });
        sleeping_ = false;
        since = std::chrono::steady_clock::now();
      }
      std::vector<double> r;
      std::exception_ptr err;
      try {
        r = update(job_->idx, job_->bc_idx, job_->edge, job_->lr);
      } catch (...) {
        err = std::current_exception();
      }
      result_ = std::move(r);
      error_ = err;
      state_.store(kDone, std::memory_order_release);
    }
  }

  // The update's forward and hand-written backward (objective.py's terms): gradients in
  // parameters() order, the TD loss, q, the forward model's fit (undefined without pairs).
  void gradients_(const Tensor& idx, const std::optional<Tensor>& bc_idx,
                  const std::optional<Tensor>& edge, TL& grads, Tensor& loss, Tensor& q,
                  Tensor& model_fit) {
    const int64_t d = d_, n = n_;
    Tensor b = buffer_.index_select(0, idx);
    Tensor s = b.narrow(1, 0, d);
    Tensor a = b.narrow(1, d, n);
    // TD target y = r + gamma * not_done * V'(s'), on the target net's V block
    Tensor vt = mlp(b.narrow(1, d + n + 2, d), tv_w_, tv_b_, nullptr).select(1, 0);
    Tensor y = b.select(1, d + n) + b.select(1, d + n + 1) * vt * gamma_;
    const int64_t bsz = s.size(0);
    std::optional<Tensor> bc;
    if (bc_idx.has_value()) bc = bc_buffer_.index_select(0, *bc_idx);
    const int64_t nb = bc ? bc->size(0) : 0;
    // the edge targets f(a_edge), through the frozen forward model (with pairs and the model)
    Tensor s_edge;
    if (bc && edge.has_value() && hindsight_model_ > 0) s_edge = mlp(*edge, f_w_, f_b_, nullptr);
    const int64_t ne = s_edge.defined() ? s_edge.size(0) : 0;

    // ---- forward: mu on the batch (+ the pair rows, + the edge targets), V | L on the batch
    TL hm, hv;
    TL mu_in{s};
    if (bc) mu_in.push_back(bc->narrow(1, 0, d));
    if (ne) mu_in.push_back(s_edge);
    Tensor out_mu = mlp(mu_in.size() > 1 ? at::cat(mu_in, 0) : s, mu_w_, mu_b_, &hm);
    Tensor out_vl = mlp(s, vl_w_, vl_b_, &hv);
    // ---- head: Q = V - 1/2 ||L^T (a - mu)||^2
    Tensor mu_all = at::sigmoid(out_mu * mu_slope_);
    Tensor dmu_dz_all = at::addcmul(mu_all, mu_all, mu_all, -1.0).mul_(mu_slope_);
    Tensor mu = mu_all, dmu_dz = dmu_dz_all;
    if (bc) {
      mu = mu_all.narrow(0, 0, bsz);
      dmu_dz = dmu_dz_all.narrow(0, 0, bsz);
    }
    Tensor v = out_vl.select(1, 0);
    Tensor raw = out_vl.narrow(1, 1, out_vl.size(1) - 1);
    Tensor dpre = raw.narrow(1, 0, n);
    Tensor diag, ddiag;
    if (softplus_) {
      diag = at::softplus(dpre);
      ddiag = at::sigmoid(dpre);
      diag = diag + l_diag_eps_;
    } else {
      ddiag = at::exp(dpre);
      diag = ddiag + l_diag_eps_;
    }
    if (!unit_bounds_) a = (a - low_) / scale_;
    Tensor dl = a - mu;
    Tensor off, gi, yv;
    if (n > 1) {
      off = raw.narrow(1, n, raw.size(1) - n);
      gi = dl.index_select(1, rows_);
      yv = at::addmm(dl * diag, gi * off, scatter_);
    } else {
      yv = dl * diag;
    }
    q = at::add(v, yv.square().sum(1), -0.5);
    Tensor e = q - y;
    loss = at::dot(e, e) / static_cast<double>(bsz);
    Tensor dq = e * (2.0 / bsz);
    // ---- head backward
    Tensor dyv = yv * dq.unsqueeze(1);  // = -dLoss/dyv
    Tensor d_dl, d_off;
    if (n > 1) {
      Tensor dyc = dyv.index_select(1, cols_);
      d_off = gi * dyc;
      d_dl = at::addmm(dyv * diag, dyc * off, rows_onehot_);  // = -dLoss/ddl
    } else {
      d_dl = dyv * diag;
    }
    Tensor d_dpre = (dyv * dl).mul_(ddiag).neg_();
    Tensor d_mu_pre = d_dl * dmu_dz;
    Tensor dv = dq.unsqueeze(1);
    if (n > 1) d_off.neg_();
    Tensor dout_vl = n > 1 ? at::cat({dv, d_dpre, d_off}, 1) : at::cat({dv, d_dpre}, 1);
    Tensor dout_mu = d_mu_pre;
    TL model_grads = f_zero_;  // no pair batch yet: the forward model stands still
    if (bc) {  // the pair rows (mu only): hindsight_bc, hindsight_model
      Tensor mu_bc = mu_all.narrow(0, bsz, nb);
      Tensor s_bc = bc->narrow(1, 0, d), a_bc = bc->narrow(1, d, n);
      Tensor dmu_dz_bc = dmu_dz_all.narrow(0, bsz, nb);
      Tensor d_bc, d_edge;
      if (hindsight_bc_ > 0) {  // d/dz of hindsight_bc * mean ||mu - a||^2
        d_bc = mu_bc - a_bc;
        d_bc.mul_(dmu_dz_bc).mul_(2.0 * hindsight_bc_ / nb);
      }
      if (hindsight_model_ > 0) {  // the distal teacher on the pairs' mu, the batch's, the edge's
        TL mus{mu_bc, mu}, targets{s_bc, s};
        if (ne) {
          mus.push_back(mu_all.narrow(0, bsz + nb, ne));
          targets.push_back(s_edge);
        }
        Tensor d_mu = model_grads_(a_bc, s_bc, mus, targets, model_grads, model_fit);
        d_mu_pre.add_(d_mu.narrow(0, nb, bsz).mul_(dmu_dz));
        Tensor d_mu_model = d_mu.narrow(0, 0, nb).mul_(dmu_dz_bc);
        d_bc = d_bc.defined() ? d_bc.add_(d_mu_model) : d_mu_model;
        if (ne) d_edge = d_mu.narrow(0, nb + bsz, ne).mul_(dmu_dz_all.narrow(0, bsz + nb, ne));
      }
      dout_mu = ne ? at::cat({d_mu_pre, d_bc, d_edge}, 0) : at::cat({d_mu_pre, d_bc}, 0);
    }
    // ---- MLP backward, in parameters() order
    TL gw_mu, gb_mu, gw_vl, gb_vl;
    mlp_grads(hm, mu_w_, dout_mu, -1, gw_mu, gb_mu, nullptr);
    mlp_grads(hv, vl_w_, dout_vl, -1, gw_vl, gb_vl, nullptr);
    grads.clear();
    grads.reserve(params_.size());
    for (auto* part : {&gw_mu, &gb_mu, &gw_vl, &gb_vl, &model_grads})
      grads.insert(grads.end(), part->begin(), part->end());
  }

  // Forward model f (hindsight_model): rows [a | *mus] in one pass; f's gradients from the
  // fit rows, the distal teacher's gradient wrt the mu rows (f frozen for it; each
  // dimension weighted by landing_w_, objective.py's landing_weight). Returns that
  // gradient (stacked over the blocks); f's gradients and fit into grads / fit.
  Tensor model_grads_(const Tensor& a, const Tensor& s, const TL& mus, const TL& targets,
                      TL& grads, Tensor& fit) {
    const int64_t nb = a.size(0);
    TL ins{a}, outs{s};
    ins.insert(ins.end(), mus.begin(), mus.end());
    outs.insert(outs.end(), targets.begin(), targets.end());
    TL hs;
    Tensor res = mlp(at::cat(ins, 0), f_w_, f_b_, &hs).sub_(at::cat(outs, 0));
    fit = res.narrow(0, 0, nb).square().sum(1).mean();
    TL scale{res.narrow(0, 0, nb) * (2.0 / nb)};
    int64_t r0 = nb;
    for (const auto& m : mus) {
      const int64_t k = m.size(0);
      scale.push_back(res.narrow(0, r0, k) * landing_w_ * (2.0 * hindsight_model_ / k));
      r0 += k;
    }
    TL gw, gb;
    Tensor d_in;
    mlp_grads(hs, f_w_, at::cat(scale, 0), nb, gw, gb, &d_in);
    grads = gw;
    grads.insert(grads.end(), gb.begin(), gb.end());
    return d_in.narrow(0, nb, d_in.size(0) - nb);
  }

  std::vector<double> apply_grads_(TL& grads, const Tensor& loss, const Tensor& q,
                                   const Tensor& model_fit, double lr) {
    const double nan = std::numeric_limits<double>::quiet_NaN();
    for (size_t k = 0; k < masked_idx_.size(); ++k) grads[masked_idx_[k]].mul_(masks_[k]);
    found_.zero_();
    at::_amp_foreach_non_finite_check_and_unscale_(grads, found_, one_);
    TL vals{loss.reshape({1}), q.mean().reshape({1}), found_};
    if (model_fit.defined()) vals.push_back(model_fit.reshape({1}));
    Tensor host = at::cat(vals).to(at::kDouble);  // the update's one host read
    const double* h = host.data_ptr<double>();
    std::vector<double> out{h[0], h[1], h[2], model_fit.defined() ? h[3] : nan};
    if (out[2] != 0 || !std::isfinite(out[0]) || !std::isfinite(out[1])) return out;
    step_.add_(1);
    at::_fused_adam_(params_, grads, exp_avgs_, exp_avg_sqs_, {}, steps_, lr, beta1_, beta2_, 0.0,
                     adam_eps_, false, false);
    return out;
  }

  TL params_, exp_avgs_, exp_avg_sqs_;
  Tensor step_;
  TL steps_;
  std::vector<int64_t> masked_idx_;
  TL masks_;
  Tensor buffer_, bc_buffer_;
  TL mu_w_, mu_b_, vl_w_, vl_b_, f_w_, f_b_, f_zero_, tv_w_, tv_b_;
  Tensor rows_, cols_, scatter_, rows_onehot_, low_, scale_, landing_w_, found_, one_;
  int64_t d_ = 0, n_ = 0;
  double gamma_ = 0, mu_slope_ = 0, l_diag_eps_ = 0, hindsight_bc_ = 0, hindsight_model_ = 0,
         adam_eps_ = 0, beta1_ = 0, beta2_ = 0;
  int64_t num_threads_ = 1;
  bool flush_denormal_ = true;
  std::mutex mu_;                 // with cv_: the worker's sleep between bursts of updates
  std::condition_variable cv_;
  bool sleeping_ = false;
  std::thread worker_;
  std::atomic<int> state_{kIdle};  // kIdle -> (start) kPosted -> (worker) kDone -> (wait) kIdle
  std::atomic<bool> stop_{false};
  std::optional<Job> job_;        // written by start, read by the worker (ordered by state_)
  std::vector<double> result_;
  std::exception_ptr error_;
  bool softplus_ = true, unit_bounds_ = true;
};

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "muscle_naf: one NAF update in ATen, GIL released (see naf_agent_node/kernel.py)";
  py::class_<UpdateKernel>(m, "UpdateKernel")
      .def(py::init<const py::dict&, TL, TL, TL, Tensor, std::vector<int64_t>,
                    std::vector<int64_t>, TL, TL, Tensor, Tensor, TL>())
      .def("update", &UpdateKernel::update, py::arg("idx"), py::arg("bc_idx"), py::arg("edge"),
           py::arg("lr"),
           py::call_guard<py::gil_scoped_release>())
      .def("start", &UpdateKernel::start, py::arg("idx"), py::arg("bc_idx"), py::arg("edge"),
           py::arg("lr"))
      .def("gradients", &UpdateKernel::gradients, py::arg("idx"), py::arg("bc_idx"),
           py::arg("edge"),
           py::call_guard<py::gil_scoped_release>())
      .def("wait", &UpdateKernel::wait, py::call_guard<py::gil_scoped_release>());
}
