// nerfgrad C++ client: the implementation (gRPC C++ and protobuf stay inside this file).
// Behaviour mirrors clients/python/nerfgrad_client/grpc_client.py, _retry.py and errors.py.
#include "nerfgrad/client.hpp"

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <mutex>
#include <random>
#include <regex>
#include <thread>
#include <utility>

#include "nerfgrad/v1/geometry.grpc.pb.h"

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "nerfgrad_client reads the wire's little-endian float32 arrays in place: a big-endian host is not supported"
#endif

namespace pb = nerfgrad::v1;

namespace nerfgrad {

namespace {

constexpr const char* kRetryAfterKey = "retry-after-ms";  // UNAVAILABLE from a full queue: when to retry
constexpr const char* kRequestIdKey = "request-id";       // INTERNAL: the id of the server's log line
constexpr const char* kVersionKey = "scene-version";      // a query answer's scene version
constexpr const char* kFieldKey = "field";                // the offending field, where a server sends it

const char* code_name(grpc::StatusCode c) {
  switch (c) {
    case grpc::OK: return "OK";
    case grpc::CANCELLED: return "CANCELLED";
    case grpc::UNKNOWN: return "UNKNOWN";
    case grpc::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::NOT_FOUND: return "NOT_FOUND";
    case grpc::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::ABORTED: return "ABORTED";
    case grpc::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::INTERNAL: return "INTERNAL";
    case grpc::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::DATA_LOSS: return "DATA_LOSS";
    case grpc::UNAUTHENTICATED: return "UNAUTHENTICATED";
    default: return "UNKNOWN";
  }
}

/// An error raised before anything was sent (Python: status="client").
[[noreturn]] void client_error(const std::string& message, const std::string& field = "") {
  throw InvalidArgumentError(message, "client", -1, message, field, "");
}

[[noreturn]] void transport_error(const std::string& message, const std::string& status = "client", int code = -1) {
  throw TransportError(message, status, code, message, "", "");
}

std::string trailer(const grpc::ClientContext& ctx, const char* key) {
  const auto& md = ctx.GetServerTrailingMetadata();
  auto it = md.find(key);
  return it == md.end() ? std::string() : std::string(it->second.data(), it->second.size());
}

/// The names a request field may start with, in the server's messages (geometry.proto's fields,
/// and the RMP parameters as params.<name>).
bool known_field(const std::string& f) {
  static const char* names[] = {"scene", "points", "radius", "radii", "method", "states", "position", "velocity",
                                "goal", "params", "dt", "max_steps", "tolerance", "start", "guide", "obstacles"};
  std::string head = f.substr(0, f.find_first_of(".["));
  for (const char* n : names)
    if (head == n) return true;
  return false;
}

}  // namespace

/// The offending field named by a server message, "" where it names none. The gRPC server sends
/// the field only in its message (REST puts it in the problem document's "field"), in a few
/// fixed wordings: "'points' must ...", "points[0][0] is not finite", "radius 99 is outside ...",
/// "RMP parameter 'goal_alpha' must ...", "200000 points in 'points', ...", "no scene named ...".
/// A live obstacle's field keeps its index: "'obstacles[0].sphere.radius' = -1 is outside ...".
std::string field_from_message(const std::string& details) {
  static const std::regex scene(R"(^no scene named )");
  static const std::regex method(R"(^unknown distance method )");
  static const std::regex param(R"(^RMP parameter '([a-z_]+)')");
  static const std::regex in_field(R"(^\d+ points in '([A-Za-z_][\w.]*)')");
  static const std::regex one_of(R"(^give exactly one of '([A-Za-z_][\w.]*)')");
  static const std::regex quoted(R"(^'([A-Za-z_][\w.]*)')");
  static const std::regex leading(R"(^([A-Za-z_][\w.]*)(\[\d+\])*(?=[\[:= ]))");
  static const std::regex obstacle(R"(^'?(obstacles(\[\d+\](\.[a-z_]+)*)?)(?=['\[:= ]))");
  std::smatch m;
  if (std::regex_search(details, m, obstacle)) return m[1].str();
  if (std::regex_search(details, m, scene)) return "scene";
  if (std::regex_search(details, m, method)) return "method";
  if (std::regex_search(details, m, param)) return "params." + m[1].str();
  for (const auto* re : {&in_field, &one_of, &quoted, &leading})
    if (std::regex_search(details, m, *re) && known_field(m[1].str())) return m[1].str();
  return "";
}

// ---------------------------------------------------------------------------------------------
// Errors

Error::Error(std::string message, std::string status, int code, std::string details, std::string field,
             std::string request_id)
    : std::runtime_error(message),
      message_(std::move(message)),
      status_(std::move(status)),
      code_(code),
      details_(std::move(details)),
      field_(std::move(field)),
      request_id_(std::move(request_id)) {}

OverloadedError::OverloadedError(std::string message, std::string status, int code, std::string details,
                                 std::string field, std::string request_id, double retry_after_s)
    : Error(std::move(message), std::move(status), code, std::move(details), std::move(field), std::move(request_id)),
      retry_after_(retry_after_s) {}

bool retryable(const Error& e) {
  return dynamic_cast<const OverloadedError*>(&e) != nullptr || dynamic_cast<const TransportError*>(&e) != nullptr;
}

const char* error_class(const Error& e) {
  if (dynamic_cast<const InvalidArgumentError*>(&e)) return "InvalidArgumentError";
  if (dynamic_cast<const NotFoundError*>(&e)) return "NotFoundError";
  if (dynamic_cast<const TooLargeError*>(&e)) return "TooLargeError";
  if (dynamic_cast<const OverloadedError*>(&e)) return "OverloadedError";
  if (dynamic_cast<const TransportError*>(&e)) return "TransportError";
  if (dynamic_cast<const DeadlineExceededError*>(&e)) return "DeadlineExceededError";
  if (dynamic_cast<const ServerError*>(&e)) return "ServerError";
  return "NerfgradError";
}

namespace {

/// Throw the typed error for a failed call (Python's map_rpc_error): UNAVAILABLE with the
/// server's retry-after-ms trailer is an overloaded scene; without it, the server could not be reached.
[[noreturn]] void throw_status(const grpc::Status& st, const grpc::ClientContext& ctx) {
  const grpc::StatusCode c = st.error_code();
  const std::string details = st.error_message();
  const std::string name = code_name(c);
  const std::string message = name + ": " + details;
  std::string field = trailer(ctx, kFieldKey);
  if (field.empty()) field = field_from_message(details);
  const std::string rid = trailer(ctx, kRequestIdKey);
  const int code = static_cast<int>(c);
  switch (c) {
    case grpc::INVALID_ARGUMENT:
    case grpc::OUT_OF_RANGE: throw InvalidArgumentError(message, name, code, details, field, rid);
    case grpc::NOT_FOUND: throw NotFoundError(message, name, code, details, field, rid);
    case grpc::RESOURCE_EXHAUSTED: throw TooLargeError(message, name, code, details, field, rid);
    case grpc::DEADLINE_EXCEEDED: throw DeadlineExceededError(message, name, code, details, field, rid);
    case grpc::CANCELLED: throw TransportError(message, name, code, details, field, rid);
    case grpc::UNAVAILABLE: {
      const std::string hint = trailer(ctx, kRetryAfterKey);
      if (!hint.empty()) {
        double ms = 0;
        try {
          ms = std::stod(hint);
        } catch (const std::exception&) {
          ms = 0;
        }
        throw OverloadedError(message, name, code, details, field, rid, ms / 1000.0);
      }
      throw TransportError(message, name, code, details, field, rid);
    }
    default: throw ServerError(message, name, code, details, field, rid);
  }
}

void set_deadline(grpc::ClientContext& ctx, const std::optional<double>& timeout_s) {
  if (timeout_s) {
    auto d = std::chrono::duration_cast<std::chrono::system_clock::duration>(std::chrono::duration<double>(*timeout_s));
    ctx.set_deadline(std::chrono::system_clock::now() + d);
  }
}

std::vector<float> decode_f32(const std::string& bytes, std::size_t cols, const char* name) {
  if (bytes.size() % (4 * cols) != 0)
    throw ServerError(std::string(name) + ": " + std::to_string(bytes.size()) +
                          " bytes is not a whole number of rows of " + std::to_string(cols) + " float32 values",
                      "client", -1, "", "", "");
  std::vector<float> out(bytes.size() / 4);
  if (!bytes.empty()) std::memcpy(out.data(), bytes.data(), bytes.size());
  return out;
}

void append_f32(std::vector<float>& out, const std::string& bytes, std::size_t cols, const char* name) {
  std::vector<float> part = decode_f32(bytes, cols, name);
  out.insert(out.end(), part.begin(), part.end());
}

std::string encode_points(const Points& p) {
  if (p.size() && p.data() == nullptr) client_error("points: a null pointer with " + std::to_string(p.size()) +
                                                   " points", "points");
  return std::string(reinterpret_cast<const char*>(p.data()), p.size() * 3 * sizeof(float));
}

pb::Vec3 vec3(const Vec3& v) {
  pb::Vec3 m;
  m.set_x(v[0]);
  m.set_y(v[1]);
  m.set_z(v[2]);
  return m;
}

Vec3 from_vec3(const pb::Vec3& m) { return {m.x(), m.y(), m.z()}; }

/// The wire's ObstacleSet for `obstacles`, into `out` (cleared first). Values travel as given:
/// the server judges them and names the field it refuses; a cloud that cannot be read (a null
/// pointer) is refused here, as Python's client refuses one that is not (P, 3).
void encode_obstacles(const Obstacles& obstacles, pb::ObstacleSet* out) {
  out->Clear();
  out->mutable_obstacles()->Reserve(static_cast<int>(obstacles.size()));
  for (std::size_t i = 0; i < obstacles.size(); ++i) {
    const Obstacle& o = obstacles[i];
    pb::Obstacle* m = out->add_obstacles();
    if (const auto* s = std::get_if<Sphere>(&o)) {
      *m->mutable_sphere()->mutable_center() = vec3(s->center);
      m->mutable_sphere()->set_radius(s->radius);
    } else if (const auto* b = std::get_if<Box>(&o)) {
      pb::Box* mb = m->mutable_box();
      *mb->mutable_center() = vec3(b->center);
      *mb->mutable_half_extents() = vec3(b->half_extents);
      if (b->rotation) {
        pb::Quaternion* q = mb->mutable_rotation();
        q->set_w((*b->rotation)[0]);
        q->set_x((*b->rotation)[1]);
        q->set_y((*b->rotation)[2]);
        q->set_z((*b->rotation)[3]);
      }
    } else if (const auto* c = std::get_if<Capsule>(&o)) {
      pb::Capsule* mc = m->mutable_capsule();
      *mc->mutable_a() = vec3(c->a);
      *mc->mutable_b() = vec3(c->b);
      mc->set_radius(c->radius);
    } else {
      const auto& p = std::get<PointCloud>(o);
      const std::string field = "obstacles[" + std::to_string(i) + "].points.points";
      if (p.points.size() && p.points.data() == nullptr)
        client_error(field + ": a null pointer with " + std::to_string(p.points.size()) + " points", field);
      pb::PointCloud* mp = m->mutable_points();
      mp->set_points(reinterpret_cast<const char*>(p.points.data()), p.points.size() * 3 * sizeof(float));
      mp->set_radius(p.radius);
    }
  }
}

#define NERFGRAD_RMP_FIELDS(X)                                                                              \
  X(goal_alpha) X(goal_beta) X(goal_c) X(goal_weight) X(obstacle_eta_rep) X(obstacle_nu_rep) X(obstacle_eta_damp) \
  X(obstacle_nu_damp) X(obstacle_eps_damp) X(obstacle_c) X(obstacle_r) X(dt) X(goal_weight_near) X(goal_sigma)

pb::RmpParams params_message(const RmpParams& p) {
  pb::RmpParams m;
#define X(n) \
  if (p.n) m.set_##n(*p.n);
  NERFGRAD_RMP_FIELDS(X)
#undef X
  return m;
}

RmpParams params_from(const pb::RmpParams& m) {
  RmpParams p;
#define X(n) \
  if (m.has_##n()) p.n = m.n();
  NERFGRAD_RMP_FIELDS(X)
#undef X
  return p;
}

SceneInfo scene_info(const pb::Scene& m) {
  SceneInfo s;
  s.name = m.name();
  s.units = m.units();
  s.bounds_min = from_vec3(m.bounds_min());
  s.bounds_max = from_vec3(m.bounds_max());
  s.radius_min = m.radius_min();
  s.radius_max = m.radius_max();
  s.distance_method = m.distance_method();
  s.max_points = m.max_points();
  s.default_params = params_from(m.default_params());
  s.metadata_json = m.metadata_json();
  s.version = m.version();
  s.lipschitz = m.lipschitz();
  return s;
}

std::mt19937_64& rng() {
  thread_local std::mt19937_64 g{std::random_device{}()};
  return g;
}

void sleep_s(double s) {
  if (s > 0) std::this_thread::sleep_for(std::chrono::duration<double>(s));
}

}  // namespace

bool RmpParams::empty() const {
#define X(n) \
  if (n) return false;
  NERFGRAD_RMP_FIELDS(X)
#undef X
  return true;
}

Points::Points(const std::vector<float>& xyz) : data_(xyz.data()), n_(xyz.size() / 3) {
  if (xyz.size() % 3)
    client_error("points must hold 3 floats per point (x, y, z), got " + std::to_string(xyz.size()) + " floats",
                 "points");
}

#ifdef NERFGRAD_HAS_SPAN
Points::Points(std::span<const float> xyz) : data_(xyz.data()), n_(xyz.size() / 3) {
  if (xyz.size() % 3)
    client_error("points must hold 3 floats per point (x, y, z), got " + std::to_string(xyz.size()) + " floats",
                 "points");
}
#endif

double RetryPolicy::delay(int attempt, const Error& error) {
  ++retried_;
  const double cap = std::min(max_backoff, backoff * std::pow(2.0, attempt));
  const double wait = std::uniform_real_distribution<double>(0.0, cap > 0 ? cap : 0.0)(rng());
  if (const auto* o = dynamic_cast<const OverloadedError*>(&error); o && o->retry_after() > 0)
    return std::max(wait, std::min(o->retry_after(), max_backoff));
  return wait;
}

// ---------------------------------------------------------------------------------------------
// Client

struct Client::Impl {
  ClientOptions options;
  RetryPolicy retry;
  std::mutex retry_mu;  // the policy's counter and the jitter, shared by the threads calling
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<pb::Geometry::Stub> stub;

  explicit Impl(ClientOptions o) : options(std::move(o)) {
    retry.retries = options.retries;
    retry.backoff = options.backoff;
    retry.max_backoff = options.max_backoff;
    grpc::ChannelArguments args;
    args.SetMaxSendMessageSize(options.max_message_bytes);
    args.SetMaxReceiveMessageSize(options.max_message_bytes);
    channel = grpc::CreateCustomChannel(options.target, grpc::InsecureChannelCredentials(), args);
    stub = pb::Geometry::NewStub(channel);
  }

  double delay(int attempt, const Error& e) {
    std::lock_guard<std::mutex> lock(retry_mu);
    return retry.delay(attempt, e);
  }
  int retries() {
    std::lock_guard<std::mutex> lock(retry_mu);
    return retry.retries;
  }

  /// fn() with `retries` repeats on the retryable errors (Python's RetryPolicy.call).
  template <class Fn>
  auto call(Fn&& fn) -> decltype(fn()) {
    const int n = retries();
    for (int attempt = 0;; ++attempt) {
      try {
        return fn();
      } catch (const Error& e) {
        if (!retryable(e) || attempt >= n) throw;
        sleep_s(delay(attempt, e));
      }
    }
  }

  std::optional<double> deadline(const Timeout& t) const { return t ? t : options.timeout; }

  template <class Req, class Resp>
  Resp unary(grpc::Status (pb::Geometry::Stub::*method)(grpc::ClientContext*, const Req&, Resp*), const Req& req,
             const Timeout& timeout, std::string* version = nullptr) {
    const auto d = deadline(timeout);
    return call([&] {
      grpc::ClientContext ctx;
      set_deadline(ctx, d);
      Resp resp;
      grpc::Status st = (stub.get()->*method)(&ctx, req, &resp);
      if (!st.ok()) throw_status(st, ctx);
      if (version) *version = trailer(ctx, kVersionKey);
      return resp;
    });
  }
};

Client::Client(ClientOptions options) : impl_(std::make_shared<Impl>(std::move(options))) {}
Client::~Client() = default;
Client::Client(Client&&) noexcept = default;
Client& Client::operator=(Client&&) noexcept = default;

RetryPolicy& Client::retry() { return impl_->retry; }
const ClientOptions& Client::options() const { return impl_->options; }

std::vector<SceneInfo> Client::list_scenes(Timeout timeout) {
  auto r = impl_->unary(&pb::Geometry::Stub::ListScenes, pb::ListScenesRequest(), timeout);
  std::vector<SceneInfo> out;
  for (const auto& s : r.scenes()) out.push_back(scene_info(s));
  return out;
}

SceneInfo Client::scene(std::string_view scene, Timeout timeout) {
  pb::GetSceneRequest req;
  req.set_scene(std::string(scene));
  return scene_info(impl_->unary(&pb::Geometry::Stub::GetScene, req, timeout));
}

namespace {

// The requests of the query and motion calls; `obstacles` null: the field unset (the scene alone).

pb::OccupancyRequest occupancy_request(std::string_view scene, const Points& points, const Obstacles* obstacles) {
  pb::OccupancyRequest req;
  req.set_scene(std::string(scene));
  req.set_points(encode_points(points));
  if (obstacles) encode_obstacles(*obstacles, req.mutable_obstacles());
  return req;
}

template <class Req>
Req points_request(std::string_view scene, const Points& points, std::string_view method, const Obstacles* obstacles) {
  Req req;
  req.set_scene(std::string(scene));
  req.set_points(encode_points(points));
  req.set_method(std::string(method));
  if (obstacles) encode_obstacles(*obstacles, req.mutable_obstacles());
  return req;
}

pb::EsdfBoxRequest box_request(std::string_view scene, const Vec3& lo, const Vec3& hi, std::uint32_t nx,
                               std::uint32_t ny, std::uint32_t nz, bool gradient, std::string_view method,
                               const Obstacles* obstacles) {
  pb::EsdfBoxRequest req;
  req.set_scene(std::string(scene));
  *req.mutable_lo() = vec3(lo);
  *req.mutable_hi() = vec3(hi);
  req.set_nx(nx);
  req.set_ny(ny);
  req.set_nz(nz);
  req.set_gradient(gradient);
  req.set_method(std::string(method));
  if (obstacles) encode_obstacles(*obstacles, req.mutable_obstacles());
  return req;
}

BoxAnswer box_answer(const pb::EsdfBoxResponse& r, bool gradient) {
  BoxAnswer out{decode_f32(r.distance(), 1, "distance"), {}, r.nx(), r.ny(), r.nz(), r.method(), r.scene_version()};
  if (gradient) out.gradient = decode_f32(r.gradient(), 3, "gradient");
  return out;
}

pb::RmpStepRequest rmp_request(std::string_view scene, const std::vector<RobotState>& states, const RmpParams& params,
                               const Obstacles* obstacles) {
  pb::RmpStepRequest req;
  req.set_scene(std::string(scene));
  for (const auto& s : states) {
    auto* m = req.add_states();
    *m->mutable_position() = vec3(s.position);
    *m->mutable_velocity() = vec3(s.velocity);
    *m->mutable_goal() = vec3(s.goal);
  }
  if (!params.empty()) *req.mutable_params() = params_message(params);
  if (obstacles) encode_obstacles(*obstacles, req.mutable_obstacles());
  return req;
}

std::string radii_bytes(const std::vector<float>& radii) {
  return std::string(reinterpret_cast<const char*>(radii.data()), radii.size() * sizeof(float));
}

}  // namespace

Occupancy Client::occupancy(std::string_view scene, Points points, double radius, Timeout timeout) {
  pb::OccupancyRequest req = occupancy_request(scene, points, nullptr);
  req.set_radius(radius);
  auto r = impl_->unary(&pb::Geometry::Stub::Occupancy, req, timeout);
  return {decode_f32(r.probability(), 1, "probability"), r.scene_version()};
}

Occupancy Client::occupancy(std::string_view scene, Points points, double radius, const Obstacles& obstacles,
                            Timeout timeout) {
  pb::OccupancyRequest req = occupancy_request(scene, points, &obstacles);
  req.set_radius(radius);
  auto r = impl_->unary(&pb::Geometry::Stub::Occupancy, req, timeout);
  return {decode_f32(r.probability(), 1, "probability"), r.scene_version()};
}

Occupancy Client::occupancy(std::string_view scene, Points points, const std::vector<float>& radii, Timeout timeout) {
  pb::OccupancyRequest req = occupancy_request(scene, points, nullptr);
  req.set_radii(radii_bytes(radii));
  auto r = impl_->unary(&pb::Geometry::Stub::Occupancy, req, timeout);
  return {decode_f32(r.probability(), 1, "probability"), r.scene_version()};
}

Occupancy Client::occupancy(std::string_view scene, Points points, const std::vector<float>& radii,
                            const Obstacles& obstacles, Timeout timeout) {
  pb::OccupancyRequest req = occupancy_request(scene, points, &obstacles);
  req.set_radii(radii_bytes(radii));
  auto r = impl_->unary(&pb::Geometry::Stub::Occupancy, req, timeout);
  return {decode_f32(r.probability(), 1, "probability"), r.scene_version()};
}

Esdf Client::esdf(std::string_view scene, Points points, std::string_view method, Timeout timeout) {
  auto r = impl_->unary(&pb::Geometry::Stub::Esdf, points_request<pb::EsdfRequest>(scene, points, method, nullptr),
                        timeout);
  return {decode_f32(r.distance(), 1, "distance"), r.scene_version()};
}

Esdf Client::esdf(std::string_view scene, Points points, const Obstacles& obstacles, std::string_view method,
                  Timeout timeout) {
  auto r = impl_->unary(&pb::Geometry::Stub::Esdf,
                        points_request<pb::EsdfRequest>(scene, points, method, &obstacles), timeout);
  return {decode_f32(r.distance(), 1, "distance"), r.scene_version()};
}

Distances Client::gradient(std::string_view scene, Points points, std::string_view method, Timeout timeout) {
  auto r = impl_->unary(&pb::Geometry::Stub::Gradient,
                        points_request<pb::GradientRequest>(scene, points, method, nullptr), timeout);
  return {decode_f32(r.distance(), 1, "distance"), decode_f32(r.gradient(), 3, "gradient"), r.scene_version()};
}

Distances Client::gradient(std::string_view scene, Points points, const Obstacles& obstacles, std::string_view method,
                           Timeout timeout) {
  auto r = impl_->unary(&pb::Geometry::Stub::Gradient,
                        points_request<pb::GradientRequest>(scene, points, method, &obstacles), timeout);
  return {decode_f32(r.distance(), 1, "distance"), decode_f32(r.gradient(), 3, "gradient"), r.scene_version()};
}

BoxAnswer Client::esdf_box(std::string_view scene, const Vec3& lo, const Vec3& hi, std::uint32_t nx, std::uint32_t ny,
                           std::uint32_t nz, bool gradient, std::string_view method, Timeout timeout) {
  return box_answer(impl_->unary(&pb::Geometry::Stub::EsdfBox,
                                 box_request(scene, lo, hi, nx, ny, nz, gradient, method, nullptr), timeout),
                    gradient);
}

BoxAnswer Client::esdf_box(std::string_view scene, const Vec3& lo, const Vec3& hi, std::uint32_t nx, std::uint32_t ny,
                           std::uint32_t nz, const Obstacles& obstacles, bool gradient, std::string_view method,
                           Timeout timeout) {
  return box_answer(impl_->unary(&pb::Geometry::Stub::EsdfBox,
                                 box_request(scene, lo, hi, nx, ny, nz, gradient, method, &obstacles), timeout),
                    gradient);
}

namespace {

RmpResult rmp_result(const pb::RmpStepResponse& r, std::string version) {
  RmpResult out;
  out.scene_version = std::move(version);
  for (const auto& x : r.results()) {
    const Vec3 a = from_vec3(x.acceleration()), g = from_vec3(x.gradient());
    out.acceleration.insert(out.acceleration.end(), a.begin(), a.end());
    out.distance.push_back(x.distance());
    out.gradient.insert(out.gradient.end(), g.begin(), g.end());
  }
  return out;
}

}  // namespace

RmpResult Client::rmp_step(std::string_view scene, const std::vector<RobotState>& states, const Obstacles& obstacles,
                           const RmpParams& params, Timeout timeout) {
  std::string version;
  auto r = impl_->unary(&pb::Geometry::Stub::RmpStep, rmp_request(scene, states, params, &obstacles), timeout,
                        &version);
  return rmp_result(r, std::move(version));
}

RmpResult Client::rmp_step(std::string_view scene, const std::vector<RobotState>& states, const RmpParams& params,
                           Timeout timeout) {
  std::string version;
  auto r = impl_->unary(&pb::Geometry::Stub::RmpStep, rmp_request(scene, states, params, nullptr), timeout, &version);
  return rmp_result(r, std::move(version));
}

Rollout Client::rollout(std::string_view scene, const Vec3& start, const Vec3& goal, const RolloutOptions& o,
                        Timeout timeout) {
  pb::RolloutRequest req;
  req.set_scene(std::string(scene));
  *req.mutable_start() = vec3(start);
  *req.mutable_goal() = vec3(goal);
  if (o.dt) req.set_dt(*o.dt);
  if (o.max_steps) req.set_max_steps(*o.max_steps);
  if (o.tolerance) req.set_tolerance(*o.tolerance);
  if (!o.params.empty()) *req.mutable_params() = params_message(o.params);
  req.set_guide(o.guide);
  if (!o.obstacles.empty()) encode_obstacles(o.obstacles, req.mutable_obstacles());
  const auto d = impl_->deadline(timeout);
  return impl_->call([&] {
    grpc::ClientContext ctx;
    set_deadline(ctx, d);
    auto reader = impl_->stub->Rollout(&ctx, req);
    Rollout out;
    bool summary = false;
    pb::RolloutResponse m;
    while (reader->Read(&m)) {
      if (m.has_summary()) {
        const auto& s = m.summary();
        out.status = s.status();
        out.steps = s.steps();
        out.min_clearance = s.min_clearance();
        out.path_length = s.path_length();
        summary = true;
      } else if (m.has_chunk()) {
        const auto& c = m.chunk();
        append_f32(out.positions, c.positions(), 3, "positions");
        append_f32(out.velocities, c.velocities(), 3, "velocities");
        append_f32(out.distance, c.distance(), 1, "distance");
        append_f32(out.accelerations, c.accelerations(), 3, "accelerations");
      }
    }
    grpc::Status st = reader->Finish();
    if (!st.ok()) throw_status(st, ctx);
    if (!summary) transport_error("Rollout stream ended without a summary");
    out.scene_version = trailer(ctx, kVersionKey);
    return out;
  });
}

// ---------------------------------------------------------------------------------------------
// Plan streams

struct PlanStream::Impl {
  std::shared_ptr<Client::Impl> client;
  std::string scene;
  PlanOptions options;
  Vec3 goal;                   // the goal in force: the stream's, then the last one a state gave
  std::optional<RmpParams> params;  // the overrides in force: the stream's, then the last ones a state gave
  /// The live obstacles in force, encoded: the stream's (PlanOptions), then the last set a state
  /// gave (nullopt: none given yet). The server's stream kept them; a reopened one is given them
  /// again in its first message, as the Python client's _Resume does.
  std::optional<pb::ObstacleSet> obstacles;
  int reconnects = 0;
  bool closed = false;

  // the raw stream now open
  std::unique_ptr<grpc::ClientContext> ctx;
  std::unique_ptr<grpc::ClientReaderWriter<pb::PlanRequest, pb::PlanResponse>> rw;
  std::uint64_t seq = 0;
  bool raw_done = false;  // Finish() called (or the stream cancelled)
  Vec3 open_goal{};
  std::optional<RmpParams> open_params;

  void open() {
    ctx = std::make_unique<grpc::ClientContext>();
    set_deadline(*ctx, options.timeout);
    rw = client->stub->Plan(ctx.get());
    seq = 0;
    raw_done = false;
    open_goal = goal;
    open_params = params;
  }

  grpc::Status finish() {
    raw_done = true;
    return rw->Finish();
  }

  void cancel_raw() {
    if (!rw || raw_done) return;
    ctx->TryCancel();
    finish();
  }

  /// The stream's status after it ended under us: its error (OK: "ended by the server").
  [[noreturn]] void ended(bool on_write) {
    grpc::Status st = finish();
    if (on_write && st.error_code() == grpc::INTERNAL)  // a write that raced the end (as the Python client)
      transport_error("UNAVAILABLE: the stream ended before this state was sent (" + st.error_message() + ")",
                      "UNAVAILABLE", grpc::UNAVAILABLE);
    if (st.ok()) transport_error("plan stream ended by the server", "OK", grpc::OK);
    throw_status(st, *ctx);
  }

  /// One state on the raw stream. `replace`: this state gives a new obstacle set (already in
  /// `obstacles`); the first message of a stream carries the set in force either way.
  PlanStep raw_step(const Vec3& p, const Vec3& v, const std::optional<Vec3>& g,
                    const std::optional<RmpParams>& prm, bool replace) {
    if (raw_done) transport_error("plan stream is closed");
    const bool first = seq == 0;
    pb::PlanRequest req;
    *req.mutable_position() = vec3(p);
    *req.mutable_velocity() = vec3(v);
    if (first) {
      req.set_scene(scene);
      req.set_guide(options.guide);
      *req.mutable_goal() = vec3(g ? *g : open_goal);
      const auto& pp = prm ? prm : open_params;
      if (pp && !pp->empty()) *req.mutable_params() = params_message(*pp);
    } else {
      if (g) *req.mutable_goal() = vec3(*g);
      if (prm) *req.mutable_params() = params_message(*prm);
    }
    // The set travels by swap, not copy (a cloud may be megabytes): Write serialises the message
    // before it returns, and the set goes back to `obstacles` before anything can throw.
    const bool send_obstacles = obstacles && (first || replace);
    if (send_obstacles) req.mutable_obstacles()->Swap(&*obstacles);
    const bool written = rw->Write(req);
    if (send_obstacles) req.mutable_obstacles()->Swap(&*obstacles);
    if (!written) ended(true);
    pb::PlanResponse m;
    if (!rw->Read(&m)) ended(false);
    ++seq;
    PlanStep s;
    s.acceleration = from_vec3(m.acceleration());
    s.distance = m.distance();
    s.gradient = from_vec3(m.gradient());
    s.seq = m.seq();
    s.target = from_vec3(m.target());
    return s;
  }

  PlanStep step(const Vec3& p, const Vec3& v, std::optional<Vec3> g, const std::optional<RmpParams>& prm,
                const std::optional<Obstacles>& o) {
    if (closed) transport_error("plan stream is closed");
    bool replace = false;
    if (o) {  // encoded first: a set refused here leaves the stream as it was
      pb::ObstacleSet set;
      encode_obstacles(*o, &set);
      obstacles = std::move(set);
      replace = true;
    }
    if (g) goal = *g;
    if (prm) params = prm;
    const int n = client->retries();
    for (int attempt = 0;; ++attempt) {
      try {
        PlanStep s = raw_step(p, v, g, prm, replace);
        s.reconnects = reconnects;
        return s;
      } catch (const Error& e) {
        if (!options.reconnect || !retryable(e) || attempt >= n) {
          cancel_raw();
          closed = true;
          throw;
        }
        cancel_raw();
        sleep_s(client->delay(attempt, e));
        open();  // the goal, parameters and obstacles in force travel in its first message
        g.reset();
        replace = false;
        ++reconnects;
      }
    }
  }

  void close() {
    if (closed) return;
    closed = true;
    if (!rw || raw_done) return;
    rw->WritesDone();
    pb::PlanResponse m;
    while (rw->Read(&m)) {
    }
    grpc::Status st = finish();
    if (!st.ok() && st.error_code() != grpc::CANCELLED) throw_status(st, *ctx);
  }
};

PlanStream::PlanStream(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
PlanStream::PlanStream(PlanStream&&) noexcept = default;
PlanStream& PlanStream::operator=(PlanStream&& o) noexcept {
  if (this != &o) {
    if (impl_) impl_->cancel_raw();
    impl_ = std::move(o.impl_);
  }
  return *this;
}
PlanStream::~PlanStream() {
  if (impl_) impl_->cancel_raw();
}

PlanStep PlanStream::step(const Vec3& position, const Vec3& velocity, const std::optional<Vec3>& goal,
                          const std::optional<RmpParams>& params, const std::optional<Obstacles>& obstacles) {
  return impl_->step(position, velocity, goal, params, obstacles);
}
void PlanStream::close() { impl_->close(); }
void PlanStream::cancel() {
  impl_->closed = true;
  impl_->cancel_raw();
}
bool PlanStream::closed() const { return impl_->closed; }
int PlanStream::reconnects() const { return impl_->reconnects; }

PlanStream Client::plan(std::string_view scene, const Vec3& goal, const PlanOptions& options) {
  auto s = std::make_unique<PlanStream::Impl>();
  s->client = impl_;
  s->scene = std::string(scene);
  s->options = options;
  s->goal = goal;
  if (!options.params.empty()) s->params = options.params;
  if (!options.obstacles.empty()) {  // encoded now: the stream keeps no view of the caller's floats
    s->obstacles.emplace();
    encode_obstacles(options.obstacles, &*s->obstacles);
  }
  s->options.obstacles.clear();
  s->open();
  return PlanStream(std::move(s));
}

}  // namespace nerfgrad
