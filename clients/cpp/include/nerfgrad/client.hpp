// nerfgrad C++ client: geometry queries and the Plan control loop of a nerfgrad server, over gRPC.
//
//   nerfgrad::Client c({"127.0.0.1:50051"});
//   nerfgrad::Distances d = c.gradient("lego", points);   // points: N*3 floats, x y z per point
//   nerfgrad::PlanStream s = c.plan("lego", goal);
//   nerfgrad::PlanStep step = s.step(position, velocity);  // step.acceleration, units/s^2
//   d = c.gradient("lego", points, {nerfgrad::Sphere{{0.3, 0, 0.5}, 0.1}});  // with a live obstacle
//
// The twin of the Python client's GrpcClient (clients/python/nerfgrad_client/grpc_client.py):
// the same calls, the same retries (UNAVAILABLE, exponential backoff with full jitter, the
// server's retry-after-ms as a floor on the wait), the same Plan-stream reconnect, and one error
// class per Python error class (errors below; README.md has the table).
//
// Units and frames: positions, distances and radii in world (scene) units, in the scene's frame;
// velocities in units/s, accelerations in units/s^2, times in seconds. `gradient` is the gradient
// of the obstacle distance and points AWAY from the nearest obstacle.
//
// Points are contiguous float arrays, row-major: point i is (xyz[3i], xyz[3i+1], xyz[3i+2]).
// Answers are std::vector<float> (float32, as on the wire) or double where the proto has doubles.
// No gRPC or protobuf header is included here: the library links them privately.
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#if defined(__has_include)
#if __has_include(<span>) && __cplusplus >= 202002L
#include <span>
#define NERFGRAD_HAS_SPAN 1
#endif
#endif

namespace nerfgrad {

/// A 3-vector: a position (units), velocity (units/s), acceleration (units/s^2) or gradient.
using Vec3 = std::array<double, 3>;

/// N points as a view of 3*N contiguous floats (x, y, z per point, world units). Not owning:
/// the floats must outlive the call.
class Points {
 public:
  Points(const float* xyz, std::size_t n) : data_(xyz), n_(n) {}
  /// A vector of 3*N floats (its size must be a multiple of 3, else InvalidArgumentError).
  Points(const std::vector<float>& xyz);  // NOLINT(google-explicit-constructor)
  /// One point.
  Points(const std::array<float, 3>& p) : data_(p.data()), n_(1) {}  // NOLINT
#ifdef NERFGRAD_HAS_SPAN
  Points(std::span<const float> xyz);  // NOLINT
#endif
  const float* data() const { return data_; }
  std::size_t size() const { return n_; }  // N, the number of points

 private:
  const float* data_;
  std::size_t n_;
};

// ---------------------------------------------------------------------------------------------
// Live obstacles (proto Obstacle / ObstacleSet; Python's nerfgrad_client.obstacles): what the
// robot's own sensors track and no capture holds, merged with the scene by the server for one
// call or, on a Plan stream, until a later step replaces them. World units, the scene's frame.
// distance = min(scene, obstacles) (each shape's exact signed distance, negative inside), the
// nearer one's gradient, occupancy 1 within r of a shape. The server judges every value and
// names the field it refuses ("obstacles[2].sphere.radius"): radii and half extents in
// [0, 1e6], coordinates within +-1e6, a rotation of length within [1e-3, 1e3].

/// A unit quaternion (w, x, y, z); the server normalises it.
using Quaternion = std::array<double, 4>;

/// A ball.
struct Sphere {
  Vec3 center{};
  double radius = 0;
};

/// An oriented box: half extents along its own axes, and the rotation taking its axes to world
/// axes (nullopt: axis-aligned).
struct Box {
  Vec3 center{};
  Vec3 half_extents{};
  std::optional<Quaternion> rotation;
};

/// Every point within `radius` of the segment a-b.
struct Capsule {
  Vec3 a{}, b{};
  double radius = 0;
};

/// A depth camera's points (a Points view: 3*P contiguous floats, P points), each grown by
/// `radius` (0: the points alone). Not owning: the floats must outlive the call that takes the
/// cloud (a call, plan(), or PlanStream::step(), which copy them into the request).
struct PointCloud {
  Points points;
  double radius = 0;
};

/// One live obstacle, and a set of them (an empty set: none).
using Obstacle = std::variant<Sphere, Box, Capsule, PointCloud>;
using Obstacles = std::vector<Obstacle>;

/// Overrides of the scene's default motion-policy parameters (docs/rmp.md); an unset field keeps
/// the default. Names, units and ranges as RmpParams in proto/nerfgrad/v1/geometry.proto.
struct RmpParams {
  std::optional<double> goal_alpha, goal_beta, goal_c, goal_weight, obstacle_eta_rep, obstacle_nu_rep,
      obstacle_eta_damp, obstacle_nu_damp, obstacle_eps_damp, obstacle_c, obstacle_r, dt, goal_weight_near,
      goal_sigma;
  bool empty() const;
};

/// A scene's metadata (gRPC GetScene / ListScenes; REST GET /scenes/{scene}).
struct SceneInfo {
  std::string name;
  std::string units;           // the name of the world unit
  Vec3 bounds_min{}, bounds_max{};  // the axis-aligned box the scene answers inside (units)
  double radius_min = 0, radius_max = 0;  // the trained radius range (units)
  std::string distance_method;
  std::uint32_t max_points = 0;  // the most points one request may carry (0: not stated)
  RmpParams default_params;      // every parameter set
  std::string metadata_json;     // the scene's scene.json, as JSON text
  std::string version;           // a hash of scene.json and weights
  double lipschitz = 0;          // |d(x) - d(y)| <= L |x - y|; 0: never measured
};

/// Occupancy: P(an obstacle within the radius) at each of N points, in [0, 1].
struct Occupancy {
  std::vector<float> probability;  // N
  std::string scene_version;
};

/// Esdf: the obstacle distance at each of N points.
struct Esdf {
  std::vector<float> distance;  // N, world units
  std::string scene_version;
};

/// Gradient: the distance and its gradient at each of N points.
struct Distances {
  std::vector<float> distance;  // N, world units
  std::vector<float> gradient;  // 3*N, grad d per point, pointing away from obstacles
  std::string scene_version;
  std::size_t size() const { return distance.size(); }
};

/// A box query's answer: the distance on every node of the box [lo, hi], node (i, j, k) at
/// lo + (hi - lo) * (i/(nx-1), j/(ny-1), k/(nz-1)) (an axis of one node: lo), flat in C order
/// (x slowest: index (i*ny + j)*nz + k). Python's BoxAnswer; until 0.2 it was named Box, which
/// is now the box obstacle, as in Python.
struct BoxAnswer {
  std::vector<float> distance;  // nx*ny*nz, world units
  std::vector<float> gradient;  // with gradient: 3*nx*ny*nz, pointing away from obstacles; else empty
  std::uint32_t nx = 0, ny = 0, nz = 0;
  std::string method;           // the method that answered ("table": the scene's distance table)
  std::string scene_version;
};

/// One robot's state and goal, for RmpStep.
struct RobotState {
  Vec3 position{};  // units
  Vec3 velocity{};  // units/s
  Vec3 goal{};      // units
};

/// One motion-policy evaluation for B robots.
struct RmpResult {
  std::vector<double> acceleration;  // 3*B, units/s^2
  std::vector<double> distance;      // B, units, at each robot's position
  std::vector<double> gradient;      // 3*B, grad d, pointing away from obstacles
  std::string scene_version;         // from the scene-version trailer where the server sends one
};

/// Options of a server-side rollout; unset fields take the server's defaults.
struct RolloutOptions {
  std::optional<double> dt;                // s, [1e-4, 1]
  std::optional<std::uint32_t> max_steps;  // default 2000
  std::optional<double> tolerance;         // units, default 0.05
  RmpParams params;
  std::string guide;  // "" or "grid": follow a clear grid path; "none": the pure RMP
  /// Live obstacles, still for the whole rollout; the guide goes around them (empty: none).
  Obstacles obstacles;
};

/// A server-side rollout from start to goal: S steps, S+1 states.
struct Rollout {
  std::string status;                // "reached" | "collided" | "max_steps" | "stalled"
  std::vector<float> positions;      // 3*(S+1), units
  std::vector<float> velocities;     // 3*(S+1), units/s
  std::vector<float> accelerations;  // 3*S, units/s^2, applied from state t to t+1
  std::vector<float> distance;       // S+1, units, at each position
  double min_clearance = 0;          // units
  double path_length = 0;            // units
  std::uint32_t steps = 0;           // S
  std::string scene_version;         // from the scene-version trailer where the server sends one
};

/// The answer to one state sent on a Plan stream.
struct PlanStep {
  Vec3 acceleration{};   // units/s^2: apply until the next tick
  double distance = 0;   // units, at the sent position
  Vec3 gradient{};       // grad d, pointing away from obstacles
  std::uint64_t seq = 0; // 0-based index of the state this answers, on the stream that answered it
  Vec3 target{};         // units: where the goal attractor pulled (the goal without a guide)
  int reconnects = 0;    // with reconnect: streams reopened so far (seq restarts at 0 on each)
};

// ---------------------------------------------------------------------------------------------
// Errors: one class per Python client error class (nerfgrad_client.errors), the same gRPC codes.

/// Base of every error the client throws. `status()` is the gRPC code's name
/// ("INVALID_ARGUMENT", ...) or "client" for a request refused before it was sent (as Python's
/// status="client"); what() is "<CODE>: <server's message>", as the Python message.
class Error : public std::runtime_error {
 public:
  Error(std::string message, std::string status, int code, std::string details, std::string field,
        std::string request_id);
  const std::string& message() const { return message_; }
  const std::string& status() const { return status_; }
  int code() const { return code_; }  // grpc::StatusCode as an int; -1 for status "client"
  const std::string& details() const { return details_; }  // the server's message alone
  /// The offending request field ("points", "radius", "params.goal_alpha", ...), "" where none:
  /// from a `field` trailer where the server sends one, else read from the message's wording.
  const std::string& field() const { return field_; }
  /// The server's request id (the `request-id` trailer of an INTERNAL error, as in its log line).
  const std::string& request_id() const { return request_id_; }

 private:
  std::string message_, status_;
  int code_;
  std::string details_, field_, request_id_;
};

/// INVALID_ARGUMENT or OUT_OF_RANGE: a malformed request. Retrying it cannot succeed.
class InvalidArgumentError : public Error { using Error::Error; };
/// NOT_FOUND: no such scene on this server.
class NotFoundError : public Error { using Error::Error; };
/// RESOURCE_EXHAUSTED: more points (or cost) than the server takes in one request; split it.
class TooLargeError : public Error { using Error::Error; };
/// UNAVAILABLE with a retry-after-ms trailer: the scene's queue is full. Retried with backoff.
class OverloadedError : public Error {
 public:
  OverloadedError(std::string message, std::string status, int code, std::string details, std::string field,
                  std::string request_id, double retry_after_s);
  double retry_after() const { return retry_after_; }  // the server's hint, seconds

 private:
  double retry_after_;
};
/// UNAVAILABLE without a hint, CANCELLED, a broken stream: no answer. Retried with backoff.
class TransportError : public Error { using Error::Error; };
/// DEADLINE_EXCEEDED: the call's timeout passed first (the server abandons the work).
class DeadlineExceededError : public Error { using Error::Error; };
/// INTERNAL and every other code: the server failed on a valid request (see request_id()).
class ServerError : public Error { using Error::Error; };

/// True for the errors retried with backoff (OverloadedError, TransportError), as Python's RETRYABLE.
bool retryable(const Error& e);

/// The error's class name, the Python client's for the same error ("InvalidArgumentError", ...).
const char* error_class(const Error& e);

/// The request field a server message names ("points", "params.goal_alpha", ...), "" where it
/// names none: how Error::field() is filled when the server sends no `field` trailer.
std::string field_from_message(const std::string& details);

// ---------------------------------------------------------------------------------------------

/// Retry with exponential backoff and full jitter (Python's nerfgrad_client._retry.RetryPolicy):
/// `retries` extra attempts; the k-th waits U(0, min(max_backoff, backoff * 2^k)) seconds, and at
/// least the server's retry-after hint (capped at max_backoff) where it gave one.
struct RetryPolicy {
  int retries = 3;
  double backoff = 0.05;     // s
  double max_backoff = 2.0;  // s
  /// The wait (s) before repeat `attempt` + 1 after `error`; counts it in retried().
  double delay(int attempt, const Error& error);
  std::uint64_t retried() const { return retried_; }  // attempts repeated so far (calls and reopened streams)

 private:
  std::uint64_t retried_ = 0;
};

struct ClientOptions {
  std::string target = "127.0.0.1:50051";  // host:port of the server's gRPC port
  /// Each call's deadline (s) unless the call gives its own; nullopt: no deadline. For streams it
  /// bounds the whole stream.
  std::optional<double> timeout = 10.0;
  int retries = 3;           // extra attempts on UNAVAILABLE
  double backoff = 0.05;     // s, the first backoff cap
  double max_backoff = 2.0;  // s
  int max_message_bytes = 64 * 1024 * 1024;  // send and receive limit, as the server's
};

/// Options of a Plan stream.
struct PlanOptions {
  RmpParams params;   // overrides for the whole stream
  std::string guide;  // "" / "grid": the server's clear-path guide; "none": the pure RMP
  /// Bounds each stream (s); nullopt: no deadline (as the Python client's plan_stream default).
  std::optional<double> timeout;
  /// On a retryable error (the server drains, restarts or went away) open a new stream, with the
  /// goal in force and the parameters, and resend the state that went unanswered: at most
  /// `retries` reopenings per state, with the client's backoff (Python's reconnect=True).
  bool reconnect = false;
  /// Live obstacles from the first state on, until a step() replaces them (empty: none). Copied
  /// into the stream by plan(): a PointCloud's floats need not outlive that call.
  Obstacles obstacles;
};

class Client;

/// One Plan stream, driven in lock step: step() sends a state and returns its answer. Not
/// thread-safe: one control loop drives one stream. Destroying an open stream cancels it; close()
/// ends it cleanly (half-close, then the server's status).
class PlanStream {
 public:
  PlanStream(PlanStream&&) noexcept;
  PlanStream& operator=(PlanStream&&) noexcept;
  ~PlanStream();

  /// Send the robot's state (position in units, velocity in units/s); get the acceleration to
  /// apply (units/s^2). `goal` and `params` change the stream's goal and overrides from now on.
  /// `obstacles` replaces the live obstacles from this state on (nullopt: keep the set in force;
  /// an empty set: none any more), so send them only when they change; a reconnect resends the
  /// set in force. Copied into the request: a PointCloud's floats need not outlive the call.
  PlanStep step(const Vec3& position, const Vec3& velocity = {}, const std::optional<Vec3>& goal = std::nullopt,
                const std::optional<RmpParams>& params = std::nullopt,
                const std::optional<Obstacles>& obstacles = std::nullopt);
  /// Half-close and wait for the server to finish; throws the stream's error if it failed.
  void close();
  /// Abort at once (the server sees CANCELLED and frees the stream).
  void cancel();
  bool closed() const;
  int reconnects() const;

 private:
  friend class Client;
  struct Impl;
  explicit PlanStream(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

/// Blocking gRPC client of a nerfgrad server. Thread-safe for unary calls (one channel, shared).
class Client {
 public:
  explicit Client(ClientOptions options = {});
  ~Client();
  Client(Client&&) noexcept;
  Client& operator=(Client&&) noexcept;

  using Timeout = std::optional<double>;  // s; nullopt: the client's default

  std::vector<SceneInfo> list_scenes(Timeout timeout = std::nullopt);
  SceneInfo scene(std::string_view scene, Timeout timeout = std::nullopt);
  // Each query and motion call has a twin taking live `obstacles` (after the inputs it answers
  // for, before the options), which the server merges with the scene for that call; without
  // them, the scene alone. Rollout takes them in RolloutOptions, Plan streams in PlanOptions and
  // PlanStream::step().

  /// P(an obstacle within `radius` units) at each point.
  Occupancy occupancy(std::string_view scene, Points points, double radius, Timeout timeout = std::nullopt);
  Occupancy occupancy(std::string_view scene, Points points, double radius, const Obstacles& obstacles,
                      Timeout timeout = std::nullopt);
  /// ... with one radius per point (`radii.size()` == N).
  Occupancy occupancy(std::string_view scene, Points points, const std::vector<float>& radii,
                      Timeout timeout = std::nullopt);
  Occupancy occupancy(std::string_view scene, Points points, const std::vector<float>& radii,
                      const Obstacles& obstacles, Timeout timeout = std::nullopt);
  /// The obstacle distance at each point; `method` "" (the scene's default), "bisection" or "logit".
  Esdf esdf(std::string_view scene, Points points, std::string_view method = "", Timeout timeout = std::nullopt);
  Esdf esdf(std::string_view scene, Points points, const Obstacles& obstacles, std::string_view method = "",
            Timeout timeout = std::nullopt);
  /// The distance and its gradient (pointing away from obstacles) at each point.
  Distances gradient(std::string_view scene, Points points, std::string_view method = "",
                     Timeout timeout = std::nullopt);
  Distances gradient(std::string_view scene, Points points, const Obstacles& obstacles, std::string_view method = "",
                     Timeout timeout = std::nullopt);
  /// The distance (and with `gradient` its gradient) on every node of a box; `method` "" (the
  /// scene's distance table where it has one, else its default), "table", "bisection" or "logit".
  BoxAnswer esdf_box(std::string_view scene, const Vec3& lo, const Vec3& hi, std::uint32_t nx, std::uint32_t ny,
                     std::uint32_t nz, bool gradient = false, std::string_view method = "",
                     Timeout timeout = std::nullopt);
  BoxAnswer esdf_box(std::string_view scene, const Vec3& lo, const Vec3& hi, std::uint32_t nx, std::uint32_t ny,
                     std::uint32_t nz, const Obstacles& obstacles, bool gradient = false, std::string_view method = "",
                     Timeout timeout = std::nullopt);
  /// The next acceleration for one or many robots.
  RmpResult rmp_step(std::string_view scene, const std::vector<RobotState>& states, const RmpParams& params = {},
                     Timeout timeout = std::nullopt);
  RmpResult rmp_step(std::string_view scene, const std::vector<RobotState>& states, const Obstacles& obstacles,
                     const RmpParams& params = {}, Timeout timeout = std::nullopt);
  /// A server-side rollout from `start` to `goal` (units): the whole trajectory and how it ended;
  /// `options.obstacles`: live obstacles for the whole rollout.
  Rollout rollout(std::string_view scene, const Vec3& start, const Vec3& goal, const RolloutOptions& options = {},
                  Timeout timeout = std::nullopt);
  /// Open a Plan stream toward `goal` (units).
  PlanStream plan(std::string_view scene, const Vec3& goal, const PlanOptions& options = {});

  RetryPolicy& retry();
  const ClientOptions& options() const;

 private:
  friend class PlanStream;
  struct Impl;
  std::shared_ptr<Impl> impl_;
};

}  // namespace nerfgrad
