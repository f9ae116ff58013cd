// GoogleTest suite of the nerfgrad C++ client, against a live server.
//
// tests/test_cpp_client.py builds this, starts `nerfgrad serve` on free loopback ports and runs it
// with (the tests that need one skip without it):
//   NERFGRAD_TEST_TARGET          host:port of the server's gRPC port
//   NERFGRAD_TEST_INPUT           a folder with points.f32 (N*3 float32), states.f64 (B*9 float64:
//                                 position, velocity, goal per robot) and, for Obstacles.*,
//                                 cloud.f32 (P*3 float32, a point-cloud obstacle), written by the pytest
//   NERFGRAD_TEST_OUT             a folder this writes every call's answers to (raw little-endian
//                                 arrays, scenes.txt): the pytest compares them with the Python
//                                 client's answers on the same server, bit for bit
//   NERFGRAD_TEST_RESTART_MARKER  Reconnect only: a file this creates once its stream runs; the
//                                 pytest then restarts the server, and the stream must carry on
//
// Units: world (scene) units, seconds; gradients point away from obstacles.
#include <gtest/gtest.h>
#include <nerfgrad/client.hpp>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

using namespace std::chrono_literals;

namespace {

std::string env(const char* name) {
  const char* v = std::getenv(name);
  return v ? std::string(v) : std::string();
}

#define NEED_SERVER()                                                   \
  if (env("NERFGRAD_TEST_TARGET").empty()) GTEST_SKIP() << "NERFGRAD_TEST_TARGET is not set: no server to test against"

nerfgrad::Client client(std::optional<double> timeout = 30.0) {
  nerfgrad::ClientOptions o;
  o.target = env("NERFGRAD_TEST_TARGET");
  o.timeout = timeout;
  return nerfgrad::Client(o);
}

template <class T>
std::vector<T> read_array(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  EXPECT_TRUE(f.good()) << "cannot read " << path;
  std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  std::vector<T> out(bytes.size() / sizeof(T));
  if (!out.empty()) std::memcpy(out.data(), bytes.data(), out.size() * sizeof(T));
  return out;
}

template <class T>
void write_array(const std::string& name, const std::vector<T>& a) {
  const std::string dir = env("NERFGRAD_TEST_OUT");
  if (dir.empty()) return;
  std::ofstream f(dir + "/" + name, std::ios::binary);
  f.write(reinterpret_cast<const char*>(a.data()), static_cast<std::streamsize>(a.size() * sizeof(T)));
  ASSERT_TRUE(f.good()) << "cannot write " << dir << "/" << name;
}

void write_text(const std::string& name, const std::string& text) {
  const std::string dir = env("NERFGRAD_TEST_OUT");
  if (dir.empty()) return;
  std::ofstream f(dir + "/" + name);
  f << text;
}

std::string g17(double x) {
  char buf[40];
  std::snprintf(buf, sizeof buf, "%.17g", x);
  return buf;
}

std::string describe(const nerfgrad::SceneInfo& s) {
  std::ostringstream o;
  o << "name=" << s.name << "\nunits=" << s.units << "\n";
  for (int k = 0; k < 3; ++k) o << "bounds_min" << k << "=" << g17(s.bounds_min[k]) << "\n";
  for (int k = 0; k < 3; ++k) o << "bounds_max" << k << "=" << g17(s.bounds_max[k]) << "\n";
  o << "radius_min=" << g17(s.radius_min) << "\nradius_max=" << g17(s.radius_max) << "\n"
    << "distance_method=" << s.distance_method << "\nmax_points=" << s.max_points << "\n"
    << "version=" << s.version << "\nlipschitz=" << g17(s.lipschitz) << "\n";
  const auto& p = s.default_params;
#define P(n) \
  if (p.n) o << "param." #n "=" << g17(*p.n) << "\n";
  P(goal_alpha) P(goal_beta) P(goal_c) P(goal_weight) P(obstacle_eta_rep) P(obstacle_nu_rep) P(obstacle_eta_damp)
  P(obstacle_nu_damp) P(obstacle_eps_damp) P(obstacle_c) P(obstacle_r) P(dt) P(goal_weight_near) P(goal_sigma)
#undef P
  o << "metadata_json=" << s.metadata_json << "\n";
  return o.str();
}

double norm(const nerfgrad::Vec3& v) { return std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }

/// fn() must throw exactly error class E with this status and field.
template <class E>
void expect_error(const std::function<void()>& fn, const std::string& status, const std::string& field) {
  try {
    fn();
    ADD_FAILURE() << "no error; expected " << status << " naming '" << field << "'";
  } catch (const E& e) {
    EXPECT_EQ(e.status(), status) << e.what();
    EXPECT_EQ(e.field(), field) << e.what();
    EXPECT_EQ(std::string(e.what()).rfind(status + ": ", 0), status == "client" ? std::string::npos : 0u) << e.what();
  } catch (const nerfgrad::Error& e) {
    ADD_FAILURE() << "wrong class " << nerfgrad::error_class(e) << ": " << e.what();
  }
}

}  // namespace

// --- no server needed ------------------------------------------------------------------------------

TEST(Errors, FieldFromTheServersWording) {
  using nerfgrad::field_from_message;
  EXPECT_EQ(field_from_message("points[0][0] is not finite (NaN or inf)"), "points");
  EXPECT_EQ(field_from_message("'points' must have shape (N, 3), got [1]"), "points");
  EXPECT_EQ(field_from_message("points: 3 bytes is not a whole number of float32 values"), "points");
  EXPECT_EQ(field_from_message("200000 points in 'points', more than the limit of 100000"), "points");
  EXPECT_EQ(field_from_message("radius 99 is outside the scene's trained range [0.0075, 0.375]"), "radius");
  EXPECT_EQ(field_from_message("give exactly one of 'radius' (one for all points) or 'radii'"), "radius");
  EXPECT_EQ(field_from_message("RMP parameter 'goal_alpha' must be in [0, 1e+06] units/s^2, got -1.0"),
            "params.goal_alpha");
  EXPECT_EQ(field_from_message("states.position[0] = [100.0, 0.0, 0.0] is outside the region"), "states.position");
  EXPECT_EQ(field_from_message("no scene named 'nope' (loaded: lego)"), "scene");
  EXPECT_EQ(field_from_message("unknown distance method 'foo'; expected one of"), "method");
  EXPECT_EQ(field_from_message("dt must be in [0.0001, 1] s, got 5.0"), "dt");
  EXPECT_EQ(field_from_message("'obstacles[0].sphere.radius' = -1 is outside [0, 1e+06] (world units)"),
            "obstacles[0].sphere.radius");
  EXPECT_EQ(field_from_message("obstacles[2].box.center[1] is not finite (NaN or inf)"), "obstacles[2].box.center");
  EXPECT_EQ(field_from_message("obstacles[0].points.points[3][0] is not finite (NaN or inf)"),
            "obstacles[0].points.points");
  EXPECT_EQ(field_from_message("'obstacles[1]' must be an object with exactly one of the keys"), "obstacles[1]");
  EXPECT_EQ(field_from_message("'obstacles' must be a list of shapes, got int"), "obstacles");
  EXPECT_EQ(field_from_message("internal error (request id abc); see the server log"), "");
  EXPECT_EQ(field_from_message("server is shutting down: reconnect"), "");
}

TEST(Errors, RetryWaitsAtLeastTheServersHintAndAtMostTheCap) {
  nerfgrad::RetryPolicy p;
  p.backoff = 0.01;
  p.max_backoff = 0.5;
  nerfgrad::OverloadedError busy("UNAVAILABLE: queue full", "UNAVAILABLE", 14, "queue full", "", "", 0.2);
  nerfgrad::OverloadedError long_hint("UNAVAILABLE: queue full", "UNAVAILABLE", 14, "queue full", "", "", 30.0);
  nerfgrad::TransportError gone("UNAVAILABLE: refused", "UNAVAILABLE", 14, "refused", "", "");
  for (int attempt = 0; attempt < 8; ++attempt) {
    const double a = p.delay(attempt, busy), b = p.delay(attempt, long_hint), c = p.delay(attempt, gone);
    EXPECT_GE(a, 0.2);
    EXPECT_LE(a, 0.5);
    EXPECT_DOUBLE_EQ(b, 0.5);  // the hint, capped at max_backoff
    EXPECT_GE(c, 0.0);
    EXPECT_LE(c, std::min(0.5, 0.01 * std::pow(2.0, attempt)));
  }
  EXPECT_EQ(p.retried(), 24u);
  EXPECT_TRUE(nerfgrad::retryable(busy));
  EXPECT_TRUE(nerfgrad::retryable(gone));
  EXPECT_FALSE(nerfgrad::retryable(nerfgrad::InvalidArgumentError("x", "INVALID_ARGUMENT", 3, "x", "", "")));
}

TEST(Errors, PointsThatAreNotTriplesAreRefusedBeforeSending) {
  const std::vector<float> four{0, 0, 0, 1};
  expect_error<nerfgrad::InvalidArgumentError>([&] { nerfgrad::Points p(four); }, "client", "points");
}

// --- against the server -------------------------------------------------------------------------------

TEST(Server, EveryCallAnswersAsThePythonClient) {
  NEED_SERVER();
  const std::string in = env("NERFGRAD_TEST_INPUT");
  if (in.empty()) GTEST_SKIP() << "NERFGRAD_TEST_INPUT is not set";
  const std::vector<float> pts = read_array<float>(in + "/points.f32");
  const std::vector<double> st = read_array<double>(in + "/states.f64");
  ASSERT_FALSE(pts.empty());
  ASSERT_EQ(pts.size() % 3, 0u);
  ASSERT_EQ(st.size() % 9, 0u);
  const std::size_t n = pts.size() / 3;
  auto c = client();

  std::string all;
  for (const auto& s : c.list_scenes()) all += describe(s) + "---\n";
  write_text("list_scenes.txt", all);
  const nerfgrad::SceneInfo lego = c.scene("lego");
  write_text("scene.txt", describe(lego));
  ASSERT_FALSE(lego.version.empty());

  const nerfgrad::Occupancy occ = c.occupancy("lego", pts, 0.05);
  ASSERT_EQ(occ.probability.size(), n);
  EXPECT_EQ(occ.scene_version, lego.version);
  write_array("occupancy.f32", occ.probability);
  std::vector<float> radii(n);
  for (std::size_t i = 0; i < n; ++i) radii[i] = 0.01f + 0.3f * static_cast<float>(i) / static_cast<float>(n);
  write_array("radii.f32", radii);
  write_array("occupancy_radii.f32", c.occupancy("lego", pts, radii).probability);

  const nerfgrad::Esdf e = c.esdf("lego", pts);
  EXPECT_EQ(e.scene_version, lego.version);
  write_array("esdf.f32", e.distance);
  write_array("esdf_logit.f32", c.esdf("lego", nerfgrad::Points(pts.data(), n), "logit").distance);

  const nerfgrad::Distances d = c.gradient("lego", pts);
  ASSERT_EQ(d.size(), n);
  ASSERT_EQ(d.gradient.size(), 3 * n);
  EXPECT_EQ(d.scene_version, lego.version);
  write_array("gradient.distance.f32", d.distance);
  write_array("gradient.gradient.f32", d.gradient);
  // one point, as a control loop asks
  const nerfgrad::Distances one = c.gradient("lego", std::array<float, 3>{pts[0], pts[1], pts[2]});
  ASSERT_EQ(one.size(), 1u);
  EXPECT_EQ(one.distance[0], d.distance[0]);

  // the box around a robot, from the scene's distance table (the shipped scenes have one)
  const nerfgrad::BoxAnswer box = c.esdf_box("lego", {-0.5, -0.5, 0.0}, {0.5, 0.5, 0.5}, 8, 6, 4, true);
  ASSERT_EQ(box.distance.size(), 8u * 6u * 4u);
  ASSERT_EQ(box.gradient.size(), 3u * 8u * 6u * 4u);
  EXPECT_EQ(box.scene_version, lego.version);
  write_array("box.distance.f32", box.distance);
  write_array("box.gradient.f32", box.gradient);
  write_text("box.txt", "method=" + box.method + "\n");

  std::vector<nerfgrad::RobotState> states;
  for (std::size_t i = 0; i < st.size(); i += 9)
    states.push_back({{st[i], st[i + 1], st[i + 2]}, {st[i + 3], st[i + 4], st[i + 5]}, {st[i + 6], st[i + 7], st[i + 8]}});
  const nerfgrad::RmpResult r = c.rmp_step("lego", states);
  ASSERT_EQ(r.distance.size(), states.size());
  write_array("rmp.acceleration.f64", r.acceleration);
  write_array("rmp.distance.f64", r.distance);
  write_array("rmp.gradient.f64", r.gradient);
  nerfgrad::RmpParams prm;
  prm.obstacle_r = 0.25;
  prm.goal_alpha = 2.0;
  write_array("rmp_params.acceleration.f64", c.rmp_step("lego", states, prm).acceleration);

  const nerfgrad::Rollout ro = c.rollout("lego", {1.4, 0.0, 0.6}, {-1.4, 0.0, 0.6});
  EXPECT_EQ(ro.status, "reached");
  ASSERT_EQ(ro.positions.size(), 3u * (ro.steps + 1));
  ASSERT_EQ(ro.accelerations.size(), 3u * ro.steps);
  write_array("rollout.positions.f32", ro.positions);
  write_array("rollout.velocities.f32", ro.velocities);
  write_array("rollout.accelerations.f32", ro.accelerations);
  write_array("rollout.distance.f32", ro.distance);
  write_text("rollout.txt", "status=" + ro.status + "\nsteps=" + std::to_string(ro.steps) + "\nmin_clearance=" +
                                g17(ro.min_clearance) + "\npath_length=" + g17(ro.path_length) + "\n");
  nerfgrad::RolloutOptions ropt;
  ropt.guide = "none";
  ropt.max_steps = 50;
  ropt.dt = 0.01;
  const nerfgrad::Rollout ro2 = c.rollout("lego", {1.4, 0.0, 0.6}, {-1.4, 0.0, 0.6}, ropt);
  write_array("rollout_none.positions.f32", ro2.positions);
  write_text("rollout_none.txt", "status=" + ro2.status + "\nsteps=" + std::to_string(ro2.steps) + "\n");
}

TEST(Server, BadInputIsAnsweredWithTheRightStatusAndField) {
  NEED_SERVER();
  auto c = client();
  const std::vector<float> origin{0, 0, 0}, two(6, 0.0f);
  const std::vector<float> nan{0, std::nanf(""), 0};
  using namespace nerfgrad;
  expect_error<NotFoundError>([&] { c.esdf("nope", origin); }, "NOT_FOUND", "scene");
  expect_error<InvalidArgumentError>([&] { c.esdf("lego", nan); }, "INVALID_ARGUMENT", "points");
  expect_error<InvalidArgumentError>([&] { c.gradient("lego", Points(nullptr, 0)); }, "INVALID_ARGUMENT", "points");
  expect_error<InvalidArgumentError>([&] { c.gradient("lego", origin, "foo"); }, "INVALID_ARGUMENT", "method");
  expect_error<InvalidArgumentError>([&] { c.occupancy("lego", origin, 99.0); }, "INVALID_ARGUMENT", "radius");
  expect_error<InvalidArgumentError>([&] { c.occupancy("lego", two, std::vector<float>{0.1f}); }, "INVALID_ARGUMENT",
                                     "radii");
  const std::vector<float> many(3 * 200001, 0.0f);
  expect_error<TooLargeError>([&] { c.esdf("lego", many); }, "RESOURCE_EXHAUSTED", "points");
  RmpParams bad;
  bad.goal_alpha = -1.0;
  const RobotState ok{{1.4, 0, 0.6}, {0, 0, 0}, {-1.4, 0, 0.6}};
  expect_error<InvalidArgumentError>([&] { c.rmp_step("lego", {ok}, bad); }, "INVALID_ARGUMENT", "params.goal_alpha");
  expect_error<InvalidArgumentError>([&] { c.rmp_step("lego", {{{100, 0, 0}, {0, 0, 0}, {0, 0, 0}}}); },
                                     "INVALID_ARGUMENT", "states.position");
  expect_error<InvalidArgumentError>([&] { c.rmp_step("lego", {}); }, "INVALID_ARGUMENT", "states");
  RolloutOptions big_dt;
  big_dt.dt = 5.0;
  expect_error<InvalidArgumentError>([&] { c.rollout("lego", ok.position, ok.goal, big_dt); }, "INVALID_ARGUMENT", "dt");
  RolloutOptions guide;
  guide.guide = "x";
  expect_error<InvalidArgumentError>([&] { c.rollout("lego", ok.position, ok.goal, guide); }, "INVALID_ARGUMENT",
                                     "guide");
  // a Plan stream: the bad state's error ends the stream, which then refuses further states
  PlanStream s = c.plan("lego", {100, 0, 0});
  expect_error<InvalidArgumentError>([&] { s.step(ok.position); }, "INVALID_ARGUMENT", "goal");
  EXPECT_TRUE(s.closed());
  expect_error<TransportError>([&] { s.step(ok.position); }, "client", "");
  PlanStream s2 = c.plan("lego", ok.goal);
  s2.step(ok.position);
  expect_error<InvalidArgumentError>([&] { s2.step({0, 0, std::nan("")}); }, "INVALID_ARGUMENT", "position");
}

TEST(Server, PlanStreamAcrossLegoReachesItsGoal) {
  NEED_SERVER();
  auto c = client(std::nullopt);
  const nerfgrad::Vec3 start{1.4, 0.0, 0.6}, goal{-1.4, 0.0, 0.6};
  const double dt = 0.01, tolerance = 0.05;
  nerfgrad::Vec3 x = start, v{0, 0, 0};
  double min_clear = 1e9;
  nerfgrad::PlanStream s = c.plan("lego", goal);
  int steps = 0;
  for (; steps < 4000; ++steps) {
    const nerfgrad::PlanStep step = s.step(x, v);
    ASSERT_EQ(step.seq, static_cast<std::uint64_t>(steps));
    min_clear = std::min(min_clear, step.distance);
    for (int k = 0; k < 3; ++k) {
      v[k] += step.acceleration[k] * dt;
      x[k] += v[k] * dt;
    }
    if (norm({x[0] - goal[0], x[1] - goal[1], x[2] - goal[2]}) < tolerance && norm(v) < 0.1) break;
  }
  s.close();
  EXPECT_LT(norm({x[0] - goal[0], x[1] - goal[1], x[2] - goal[2]}), tolerance) << "after " << steps << " ticks";
  EXPECT_GT(min_clear, 0.0);
  EXPECT_LT(steps, 4000);
  EXPECT_TRUE(s.closed());
}

TEST(Server, DeadlinesFire) {
  NEED_SERVER();
  auto c = client();
  const nerfgrad::RobotState ok{{1.4, 0, 0.6}, {0, 0, 0}, {-1.4, 0, 0.6}};
  // a whole rollout cannot finish in 1 ms; the deadline error is not retried
  const auto t0 = std::chrono::steady_clock::now();
  expect_error<nerfgrad::DeadlineExceededError>([&] { c.rollout("lego", ok.position, ok.goal, {}, 0.001); },
                                                "DEADLINE_EXCEEDED", "");
  EXPECT_LT(std::chrono::steady_clock::now() - t0, 2s);
  expect_error<nerfgrad::DeadlineExceededError>([&] { c.gradient("lego", std::array<float, 3>{0, 0, 0}, "", 1e-6); },
                                                "DEADLINE_EXCEEDED", "");
  // the client's default deadline applies where a call gives none
  nerfgrad::ClientOptions o;
  o.target = env("NERFGRAD_TEST_TARGET");
  o.timeout = 0.001;
  nerfgrad::Client hasty(o);
  expect_error<nerfgrad::DeadlineExceededError>([&] { hasty.rollout("lego", ok.position, ok.goal); },
                                                "DEADLINE_EXCEEDED", "");
  // a Plan stream's timeout bounds the whole stream
  nerfgrad::PlanOptions po;
  po.timeout = 0.5;
  nerfgrad::PlanStream s = c.plan("lego", ok.goal, po);
  const auto t1 = std::chrono::steady_clock::now();
  bool fired = false;
  while (std::chrono::steady_clock::now() - t1 < 10s) {
    try {
      s.step(ok.position);
    } catch (const nerfgrad::DeadlineExceededError& e) {
      EXPECT_EQ(e.status(), "DEADLINE_EXCEEDED");
      fired = true;
      break;
    }
    std::this_thread::sleep_for(10ms);
  }
  EXPECT_TRUE(fired);
  EXPECT_GE(std::chrono::steady_clock::now() - t1, 400ms);
}

// --- live obstacles (issue 42) ---------------------------------------------------------------------

namespace {

/// The live obstacles of the comparison: tests/test_cpp_client.py's _obstacles() gives the Python
/// client the same values (decimal literals read to the same doubles in both languages), and the
/// same cloud (cloud.f32).
nerfgrad::Obstacles comparison_obstacles(const std::vector<float>& cloud) {
  using namespace nerfgrad;
  return {Sphere{{0.3, 0.0, 0.5}, 0.2},
          Box{{-0.4, 0.3, 0.3}, {0.2, 0.1, 0.15}, Quaternion{0.9238795325112867, 0.0, 0.0, 0.3826834323650898}},
          Box{{0.5, 0.5, 0.2}, {0.1, 0.1, 0.1}, std::nullopt},
          Capsule{{-0.6, -0.6, 0.2}, {0.6, -0.6, 0.8}, 0.1},
          PointCloud{cloud, 0.05}};
}

/// A Plan stream's hover point (free space on Lego) and a sphere beside it, nearer than the scene:
/// the merged distance there is the sphere's, 0.03 units.
const nerfgrad::Vec3 kHover{1.4, 0.0, 0.6};
const nerfgrad::Sphere kBeside{{1.4, 0.0, 0.65}, 0.02};
constexpr double kBesideDistance = 0.03;

}  // namespace

TEST(Obstacles, ACloudWithoutItsFloatsIsRefusedBeforeSending) {
  nerfgrad::ClientOptions o;
  o.target = "127.0.0.1:1";  // nothing listens: the refusal must come before any call
  o.retries = 0;
  nerfgrad::Client c(o);
  const nerfgrad::Obstacles bad{nerfgrad::Sphere{{0, 0, 0}, 0.1}, nerfgrad::PointCloud{nerfgrad::Points(nullptr, 4)}};
  const std::array<float, 3> p{0, 0, 0};
  expect_error<nerfgrad::InvalidArgumentError>([&] { c.esdf("lego", p, bad); }, "client",
                                               "obstacles[1].points.points");
  nerfgrad::PlanOptions po;
  po.obstacles = bad;
  expect_error<nerfgrad::InvalidArgumentError>([&] { c.plan("lego", kHover, po); }, "client",
                                               "obstacles[1].points.points");
}

TEST(Obstacles, EveryCallAnswersAsThePythonClient) {
  NEED_SERVER();
  const std::string in = env("NERFGRAD_TEST_INPUT");
  if (in.empty()) GTEST_SKIP() << "NERFGRAD_TEST_INPUT is not set";
  const std::vector<float> pts = read_array<float>(in + "/points.f32");
  const std::vector<double> st = read_array<double>(in + "/states.f64");
  const std::vector<float> cloud = read_array<float>(in + "/cloud.f32");
  ASSERT_FALSE(pts.empty());
  ASSERT_FALSE(cloud.empty());
  ASSERT_EQ(cloud.size() % 3, 0u);
  const std::size_t n = pts.size() / 3;
  const nerfgrad::Obstacles obs = comparison_obstacles(cloud);
  auto c = client();

  write_array("obst.occupancy.f32", c.occupancy("lego", pts, 0.05, obs).probability);
  std::vector<float> radii(n);
  for (std::size_t i = 0; i < n; ++i) radii[i] = 0.01f + 0.3f * static_cast<float>(i) / static_cast<float>(n);
  write_array("obst.radii.f32", radii);
  write_array("obst.occupancy_radii.f32", c.occupancy("lego", pts, radii, obs).probability);
  const nerfgrad::Esdf e = c.esdf("lego", pts, obs);
  write_array("obst.esdf.f32", e.distance);
  write_array("obst.esdf_logit.f32", c.esdf("lego", pts, obs, "logit").distance);
  const nerfgrad::Distances d = c.gradient("lego", pts, obs);
  ASSERT_EQ(d.size(), n);
  write_array("obst.gradient.distance.f32", d.distance);
  write_array("obst.gradient.gradient.f32", d.gradient);

  // the obstacles are in the answer: at the sphere's centre (point 1) the distance is -radius,
  // the gradient points away from the centre; without them the scene's distance there is > 0
  ASSERT_EQ(pts[3], 0.3f);
  EXPECT_NEAR(e.distance[1], -0.2, 1e-6);
  EXPECT_NEAR(d.distance[1], -0.2, 1e-6);
  EXPECT_GT(c.esdf("lego", pts).distance[1], 0.0f);
  int changed = 0;
  const nerfgrad::Esdf scene_only = c.esdf("lego", pts);
  for (std::size_t i = 0; i < n; ++i) {
    EXPECT_LE(e.distance[i], scene_only.distance[i]) << "point " << i;  // min(scene, obstacles)
    changed += e.distance[i] < scene_only.distance[i];
  }
  EXPECT_GE(changed, 10);
  // an empty set is no obstacles: the scene alone, bit for bit
  EXPECT_EQ(c.esdf("lego", pts, nerfgrad::Obstacles{}).distance, scene_only.distance);

  const nerfgrad::BoxAnswer box = c.esdf_box("lego", {-0.5, -0.5, 0.0}, {0.5, 0.5, 0.5}, 8, 6, 4, obs, true);
  ASSERT_EQ(box.gradient.size(), 3u * 8u * 6u * 4u);
  write_array("obst.box.distance.f32", box.distance);
  write_array("obst.box.gradient.f32", box.gradient);

  std::vector<nerfgrad::RobotState> states;
  for (std::size_t i = 0; i < st.size(); i += 9)
    states.push_back({{st[i], st[i + 1], st[i + 2]}, {st[i + 3], st[i + 4], st[i + 5]}, {st[i + 6], st[i + 7], st[i + 8]}});
  const nerfgrad::RmpResult r = c.rmp_step("lego", states, obs);
  write_array("obst.rmp.acceleration.f64", r.acceleration);
  write_array("obst.rmp.distance.f64", r.distance);
  write_array("obst.rmp.gradient.f64", r.gradient);
  nerfgrad::RmpParams prm;
  prm.obstacle_r = 0.25;
  write_array("obst.rmp_params.acceleration.f64", c.rmp_step("lego", states, obs, prm).acceleration);

  nerfgrad::RolloutOptions ro;
  ro.obstacles = obs;
  const nerfgrad::Rollout roll = c.rollout("lego", {1.4, 0.0, 0.6}, {-1.4, 0.0, 0.6}, ro);
  write_array("obst.rollout.positions.f32", roll.positions);
  write_array("obst.rollout.distance.f32", roll.distance);
  write_text("obst.rollout.txt", "status=" + roll.status + "\nsteps=" + std::to_string(roll.steps) +
                                     "\nmin_clearance=" + g17(roll.min_clearance) + "\n");
}

TEST(Obstacles, BadOnesAreRefusedNamingTheField) {
  NEED_SERVER();
  auto c = client();
  using namespace nerfgrad;
  const std::array<float, 3> origin{0, 0, 0};
  const RobotState ok{kHover, {0, 0, 0}, {-1.4, 0, 0.6}};
  expect_error<InvalidArgumentError>([&] { c.esdf("lego", origin, {Sphere{{0, 0, 0}, -1.0}}); }, "INVALID_ARGUMENT",
                                     "obstacles[0].sphere.radius");
  expect_error<InvalidArgumentError>([&] { c.gradient("lego", origin, {Sphere{{0, 0, 0}, -1.0}}); },
                                     "INVALID_ARGUMENT", "obstacles[0].sphere.radius");
  expect_error<InvalidArgumentError>(
      [&] { c.occupancy("lego", origin, 0.05, {Sphere{{0, 0, 0}, 0.1}, Capsule{{0, 0, std::nan("")}, {}, 0.1}}); },
      "INVALID_ARGUMENT", "obstacles[1].capsule.a");
  expect_error<InvalidArgumentError>([&] { c.rmp_step("lego", {ok}, {Box{{0, 0, 0}, {0.1, 0.1, 0.1}, Quaternion{}}}); },
                                     "INVALID_ARGUMENT", "obstacles[0].box.rotation");
  const std::vector<float> nan_cloud{0, 0, 0, 1, std::nanf(""), 0};
  RolloutOptions ro;
  ro.obstacles = {PointCloud{nan_cloud, 0.01}};
  expect_error<InvalidArgumentError>([&] { c.rollout("lego", ok.position, ok.goal, ro); }, "INVALID_ARGUMENT",
                                     "obstacles[0].points.points");
  expect_error<InvalidArgumentError>(
      [&] { c.esdf_box("lego", {0, 0, 0}, {0.1, 0.1, 0.1}, 2, 2, 2, {Box{{0, 0, 0}, {-0.1, 0.1, 0.1}, std::nullopt}}); },
      "INVALID_ARGUMENT", "obstacles[0].box.half_extents");
  // more shapes than the server takes (--max-obstacles, 10,000 by default)
  const Obstacles many(10001, Sphere{{0, 0, 0}, 0.01});
  expect_error<TooLargeError>([&] { c.esdf("lego", origin, many); }, "RESOURCE_EXHAUSTED", "obstacles");
  // on a Plan stream the refused set ends the stream, as any bad state does
  PlanStream s = c.plan("lego", ok.goal);
  s.step(ok.position);
  expect_error<InvalidArgumentError>([&] { s.step(ok.position, {}, {}, {}, Obstacles{Sphere{{0, 0, 0}, -1.0}}); },
                                     "INVALID_ARGUMENT", "obstacles[0].sphere.radius");
  EXPECT_TRUE(s.closed());
}

TEST(Obstacles, PlanStreamKeepsItsSetUntilAStepReplacesIt) {
  NEED_SERVER();
  auto c = client();
  using namespace nerfgrad;
  nerfgrad::PlanOptions po;
  po.guide = "none";  // hover: the goal is the position, so every tick answers at the same point
  // the scene alone at the hover point: farther than the sphere beside it
  PlanStream bare = c.plan("lego", kHover, po);
  const double scene_d = bare.step(kHover).distance;
  bare.close();
  ASSERT_GT(scene_d, kBesideDistance + 0.01) << "the hover point must be clear of the scene";

  // set on the first state, then kept: every later state (none gives obstacles) sees the sphere
  PlanStream s = c.plan("lego", kHover, po);
  EXPECT_NEAR(s.step(kHover, {}, {}, {}, Obstacles{kBeside}).distance, kBesideDistance, 1e-5);
  for (int i = 0; i < 20; ++i) {
    const PlanStep a = s.step(kHover);
    EXPECT_NEAR(a.distance, kBesideDistance, 1e-5) << "tick " << i + 1;
    EXPECT_GT(a.gradient[2], -1.0 - 1e-6);  // away from the sphere (above): downward
    EXPECT_LT(a.gradient[2], -0.99);
  }
  // replaced by an empty set: no obstacles any more, and that is kept too
  EXPECT_NEAR(s.step(kHover, {}, {}, {}, Obstacles{}).distance, scene_d, 1e-9);
  for (int i = 0; i < 5; ++i) EXPECT_NEAR(s.step(kHover).distance, scene_d, 1e-9);
  // replaced again, together with a new goal: the new set holds from this state on
  EXPECT_NEAR(s.step(kHover, {}, kHover, {}, Obstacles{kBeside}).distance, kBesideDistance, 1e-5);
  EXPECT_NEAR(s.step(kHover).distance, kBesideDistance, 1e-5);
  s.close();

  // set when the stream opens (PlanOptions), as a cloud whose floats the caller reuses at once:
  // the stream copied them, so later states still see the cloud's point beside the robot
  std::vector<float> cloud{1.4f, 0.0f, 0.65f};
  po.obstacles = {PointCloud{cloud, 0.02}};
  PlanStream t = c.plan("lego", kHover, po);
  cloud.assign({100.0f, 100.0f, 100.0f});
  po.obstacles.clear();
  for (int i = 0; i < 5; ++i) EXPECT_NEAR(t.step(kHover).distance, kBesideDistance, 1e-5) << "tick " << i;
  t.close();
}

TEST(Restart, PlanStreamReconnectsAcrossAServerRestart) {
  NEED_SERVER();
  const std::string marker = env("NERFGRAD_TEST_RESTART_MARKER");
  if (marker.empty()) GTEST_SKIP() << "NERFGRAD_TEST_RESTART_MARKER is not set: nobody restarts the server";
  nerfgrad::ClientOptions o;
  o.target = env("NERFGRAD_TEST_TARGET");
  o.timeout = std::nullopt;
  o.retries = 60;         // a restart takes the server's start-up time (tens of seconds)
  o.max_backoff = 1.0;
  nerfgrad::Client c(o);
  nerfgrad::PlanOptions po;
  po.reconnect = true;
  po.guide = "none";
  // hover: the goal is the start, so the stream runs as long as the restart takes
  const nerfgrad::Vec3 here{1.4, 0.0, 0.6};
  nerfgrad::PlanStream s = c.plan("lego", here, po);
  const auto t0 = std::chrono::steady_clock::now();
  int steps = 0, after = 0;
  bool seq_restarted = false;
  // a live obstacle given once, on the first state: the new stream must be given it again
  ASSERT_EQ(here, kHover);
  EXPECT_NEAR(s.step(here, {}, {}, {}, nerfgrad::Obstacles{kBeside}).distance, kBesideDistance, 1e-5);
  while (after < 50) {
    ASSERT_LT(std::chrono::steady_clock::now() - t0, 180s) << "no reconnect within 180 s (" << steps << " steps)";
    const nerfgrad::PlanStep step = s.step(here);
    ++steps;
    EXPECT_NEAR(step.distance, kBesideDistance, 1e-5) << "step " << steps << ", " << step.reconnects << " reconnects";
    if (steps == 20) std::ofstream(marker) << "streaming\n";
    if (step.reconnects > 0) {
      if (after == 0) seq_restarted = step.seq == 0;  // the unanswered state, answered on the new stream
      ++after;
    }
    std::this_thread::sleep_for(10ms);
  }
  s.close();
  EXPECT_GE(s.reconnects(), 1);
  EXPECT_TRUE(seq_restarted);
  EXPECT_GE(c.retry().retried(), 1u);
}
