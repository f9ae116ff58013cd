// A point robot, simulated at 100 Hz, flying across the Lego scene on accelerations streamed from
// a nerfgrad server over one gRPC Plan stream. It prints its clearance as it goes.
//
//   nerfgrad-point-robot                              # server on 127.0.0.1:50051, scene lego
//   nerfgrad-point-robot --target nerfgrad:50051 --realtime
//
// The C++ twin of clients/python/examples/point_robot.py: the same flags, the same loop and the
// same output, summary line included. Each control tick the robot sends its state (position,
// velocity) and gets back the Riemannian Motion Policy's acceleration, with the obstacle distance
// and gradient the server used; it integrates that acceleration for one tick (semi-implicit
// Euler) and sends the new state. The default start and goal lie on either side of the model, on
// a straight line through it, so the robot has to go around.
//
// Units: scene (world) units in the scene's frame, seconds; the gradient points away from obstacles.
// Exit status: 0 reached the goal, 2 did not, 1 the stream failed.
#include <nerfgrad/client.hpp>

#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <limits>
#include <string>
#include <thread>

namespace {

struct Args {
  std::string target = "127.0.0.1:50051", scene = "lego";
  nerfgrad::Vec3 start{1.4, 0.0, 0.6}, goal{-1.4, 0.0, 0.6};
  double hz = 100.0, max_time = 40.0, tolerance = 0.05, print_every = 0.5, wait = 60.0;
  bool realtime = false;
};

void usage() {
  std::puts(
      "usage: nerfgrad-point-robot [--target HOST:PORT] [--scene NAME] [--start X Y Z] [--goal X Y Z]\n"
      "                            [--hz HZ] [--max-time S] [--tolerance UNITS] [--print-every S]\n"
      "                            [--realtime] [--wait S]\n"
      "A point robot, simulated at 100 Hz, flying across a scene on accelerations streamed over one Plan stream.");
}

bool parse(int argc, char** argv, Args& a) {
  auto num = [&](int& i) {
    if (i + 1 >= argc) throw std::invalid_argument(std::string(argv[i]) + " needs a value");
    return std::stod(argv[++i]);
  };
  for (int i = 1; i < argc; ++i) {
    const std::string f = argv[i];
    if (f == "-h" || f == "--help") {
      usage();
      std::exit(0);
    } else if (f == "--target" && i + 1 < argc) {
      a.target = argv[++i];
    } else if (f == "--scene" && i + 1 < argc) {
      a.scene = argv[++i];
    } else if (f == "--start" || f == "--goal") {
      nerfgrad::Vec3& v = f == "--start" ? a.start : a.goal;
      for (double& c : v) c = num(i);
    } else if (f == "--hz") {
      a.hz = num(i);
    } else if (f == "--max-time") {
      a.max_time = num(i);
    } else if (f == "--tolerance") {
      a.tolerance = num(i);
    } else if (f == "--print-every") {
      a.print_every = num(i);
    } else if (f == "--wait") {
      a.wait = num(i);
    } else if (f == "--realtime") {
      a.realtime = true;
    } else {
      std::fprintf(stderr, "unknown argument %s\n", f.c_str());
      usage();
      return false;
    }
  }
  return true;
}

/// A float as Python's repr writes it (the shortest round-trip digits, ".0" on whole numbers).
std::string py_float(double x) {
  char buf[64];
  auto r = std::to_chars(buf, buf + sizeof buf, x);
  std::string s(buf, r.ptr);
  if (s.find_first_of(".eni") == std::string::npos) s += ".0";
  return s;
}

std::string py_list(const nerfgrad::Vec3& v) {
  return "[" + py_float(v[0]) + ", " + py_float(v[1]) + ", " + py_float(v[2]) + "]";
}

double norm(const nerfgrad::Vec3& v) { return std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }
nerfgrad::Vec3 sub(const nerfgrad::Vec3& a, const nerfgrad::Vec3& b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }

/// The scene's metadata, retrying while the server starts (a container may start first).
nerfgrad::SceneInfo wait_for_scene(nerfgrad::Client& client, const std::string& scene, double wait_s) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(wait_s);
  while (true) {
    try {
      return client.scene(scene, 5.0);
    } catch (const nerfgrad::Error& e) {
      if (std::chrono::steady_clock::now() > deadline || e.status() == "NOT_FOUND") throw;
      std::this_thread::sleep_for(std::chrono::seconds(1));
    }
  }
}

}  // namespace

int main(int argc, char** argv) {
  Args a;
  try {
    if (!parse(argc, argv, a)) return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bad arguments: %s\n", e.what());
    return 2;
  }
  const double dt = 1.0 / a.hz;
  nerfgrad::ClientOptions options;
  options.target = a.target;
  options.timeout = std::nullopt;
  nerfgrad::Client client(options);

  nerfgrad::SceneInfo info;
  try {
    info = wait_for_scene(client, a.scene, a.wait);
  } catch (const nerfgrad::Error& e) {
    std::fprintf(stderr, "no scene: %s: %s\n", nerfgrad::error_class(e), e.what());
    return 1;
  }
  std::printf("scene '%s' (%s); start %s -> goal %s, %g Hz\n", info.name.c_str(), info.units.c_str(),
              py_list(a.start).c_str(), py_list(a.goal).c_str(), a.hz);
  std::printf("%7s %7s %7s %7s %10s %7s\n", "t [s]", "x", "y", "z", "clearance", "speed");

  nerfgrad::Vec3 x = a.start, v{0, 0, 0};
  double min_clear = std::numeric_limits<double>::infinity(), path = 0.0;
  long steps = 0;
  const long n = static_cast<long>(a.max_time * a.hz);
  const long every = std::max(1L, std::lround(a.print_every * a.hz));
  const auto t0 = std::chrono::steady_clock::now();
  auto next_tick = t0;
  try {
    nerfgrad::PlanStream stream = client.plan(a.scene, a.goal);
    for (long i = 0; i < n; ++i) {
      const nerfgrad::PlanStep step = stream.step(x, v);
      min_clear = std::min(min_clear, step.distance);
      if (step.seq % every == 0)
        std::printf("%7.2f %7.3f %7.3f %7.3f %10.4f %7.3f\n", step.seq * dt, x[0], x[1], x[2], step.distance, norm(v));
      nerfgrad::Vec3 v_new, x_new;
      for (int k = 0; k < 3; ++k) {
        v_new[k] = v[k] + step.acceleration[k] * dt;  // semi-implicit Euler
        x_new[k] = x[k] + v_new[k] * dt;
      }
      path += norm(sub(x_new, x));
      x = x_new;
      v = v_new;
      ++steps;
      if (norm(sub(x, a.goal)) < a.tolerance && norm(v) < 0.1) break;
      if (a.realtime) {
        next_tick += std::chrono::duration_cast<std::chrono::steady_clock::duration>(std::chrono::duration<double>(dt));
        std::this_thread::sleep_until(next_tick);
      }
    }
    stream.close();
  } catch (const nerfgrad::Error& e) {
    std::fprintf(stderr, "stream failed: %s: %s\n", nerfgrad::error_class(e), e.what());
    return 1;
  }
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const double err = norm(sub(x, a.goal));
  const bool reached = err < a.tolerance;
  std::printf(
      "%s the goal after %ld ticks (%.2f s simulated, %.2f s wall, %.0f ticks/s); distance to goal %.3f, path %.3f, "
      "straight line %.3f, minimum clearance %.4f\n",
      reached ? "reached" : "did not reach", steps, steps * dt, wall, steps / wall, err, path,
      norm(sub(a.goal, a.start)), min_clear);
  return reached ? 0 : 2;
}
