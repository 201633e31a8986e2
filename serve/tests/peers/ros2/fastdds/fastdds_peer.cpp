// eProsima Fast DDS 2.x peer (Debian libfastrtps-dev + fastddsgen) for the vla-ros2-node interop
// tests. Runs the same step script as cyclone_peer.py (see there), subset:
//   topic <role> <ros-name> | image_qos best_effort|reliable | timeout_ms <n> | connect |
//   instruction <text...> | image <enc> <w> <h> <step> <src> expect | image ... none <ms> |
//   sleep <ms> | watchdog <max_ms>
// and prints the same lines. Floats: %.17g of the received value (exact round trip; float32 values
// are printed as the double they convert to).
//
// Build: fastddsgen -replace -d OUT ros2_msgs.idl
//        g++ -O1 -std=c++17 -IOUT -o fastdds_peer fastdds_peer.cpp OUT/ros2_msgs.cxx \
//            OUT/ros2_msgsPubSubTypes.cxx -lfastrtps -lfastcdr
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>

#include "ros2_msgs.h"
#include "ros2_msgsPubSubTypes.h"

using namespace eprosima::fastdds::dds;
using Clock = std::chrono::steady_clock;
namespace geo = geometry_msgs::msg::dds_;
namespace sen = sensor_msgs::msg::dds_;
namespace stdm = std_msgs::msg::dds_;

static double now_s() {
    return std::chrono::duration<double>(Clock::now().time_since_epoch()).count();
}

[[noreturn]] static void fail(const std::string& msg) {
    std::printf("error %s\n", msg.c_str());
    std::fflush(stdout);
    std::exit(1);
}

static void sleep_ms(double ms) {
    std::this_thread::sleep_for(std::chrono::microseconds(static_cast<long>(ms * 1000)));
}

static std::vector<uint8_t> load_src(const std::string& src) {
    if (src.rfind("zeros:", 0) == 0) return std::vector<uint8_t>(std::stoul(src.substr(6)), 0);
    std::ifstream f(src, std::ios::binary);
    if (!f) fail("cannot read " + src);
    return std::vector<uint8_t>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

template <class T>
struct Received {
    double t;
    T msg;
};

static bool is_zero(const geo::TwistStamped_& m) {
    const auto& l = m.twist().linear();
    const auto& a = m.twist().angular();
    return l.x() == 0.0 && l.y() == 0.0 && l.z() == 0.0 && a.x() == 0.0 && a.y() == 0.0 && a.z() == 0.0;
}

struct Peer {
    DomainParticipant* dp = nullptr;
    Publisher* pub = nullptr;
    Subscriber* sub = nullptr;
    std::map<std::string, std::string> topics;
    bool image_reliable = false;
    double timeout_s = 10.0;
    DataWriter *w_image = nullptr, *w_instr = nullptr;
    DataReader *r_twist = nullptr, *r_grip = nullptr, *r_action = nullptr;
    std::vector<Received<geo::TwistStamped_>> twists;
    std::vector<Received<stdm::Float64_>> grippers;
    std::vector<Received<stdm::Float32MultiArray_>> actions;
    long last_action_twist_idx = -1;
    double last_frame_sent = 0;
    int n_action = 0, n_none = 0;

    explicit Peer(int domain) {
        dp = DomainParticipantFactory::get_instance()->create_participant(domain, PARTICIPANT_QOS_DEFAULT);
        if (!dp) fail("create_participant failed");
        pub = dp->create_publisher(PUBLISHER_QOS_DEFAULT);
        sub = dp->create_subscriber(SUBSCRIBER_QOS_DEFAULT);
    }

    Topic* topic(const std::string& role, TopicDataType* t) {
        TypeSupport ts(t);
        ts.register_type(dp);
        auto it = topics.find(role);
        if (it == topics.end()) fail("no topic for " + role);
        Topic* topic = dp->create_topic("rt" + it->second, ts.get_type_name(), TOPIC_QOS_DEFAULT);
        if (!topic) fail("create_topic failed for " + role);
        return topic;
    }

    DataWriter* writer(Topic* t, bool reliable) {
        DataWriterQos q = DATAWRITER_QOS_DEFAULT;
        q.reliability().kind = reliable ? RELIABLE_RELIABILITY_QOS : BEST_EFFORT_RELIABILITY_QOS;
        q.durability().kind = VOLATILE_DURABILITY_QOS;
        q.history().kind = KEEP_LAST_HISTORY_QOS;
        q.history().depth = reliable ? 10 : 1;
        // Payloads sized per sample: the type's max size assumes 100-element sequences.
        q.endpoint().history_memory_policy = eprosima::fastrtps::rtps::DYNAMIC_REUSABLE_MEMORY_MODE;
        DataWriter* w = pub->create_datawriter(t, q);
        if (!w) fail("create_datawriter failed");
        return w;
    }

    DataReader* reader(Topic* t) {
        DataReaderQos q = DATAREADER_QOS_DEFAULT;  // best effort by default in Fast DDS 2.x
        q.reliability().kind = RELIABLE_RELIABILITY_QOS;
        q.durability().kind = VOLATILE_DURABILITY_QOS;
        q.history().kind = KEEP_LAST_HISTORY_QOS;
        q.history().depth = 10;
        q.endpoint().history_memory_policy = eprosima::fastrtps::rtps::DYNAMIC_REUSABLE_MEMORY_MODE;
        DataReader* r = sub->create_datareader(t, q);
        if (!r) fail("create_datareader failed");
        return r;
    }

    void connect() {
        w_image = writer(topic("image", new sen::Image_PubSubType()), image_reliable);
        w_instr = writer(topic("instruction", new stdm::String_PubSubType()), true);
        r_twist = reader(topic("twist", new geo::TwistStamped_PubSubType()));
        r_grip = reader(topic("gripper", new stdm::Float64_PubSubType()));
        r_action = reader(topic("action", new stdm::Float32MultiArray_PubSubType()));
        double deadline = now_s() + 20;
        for (;;) {
            PublicationMatchedStatus p1, p2;
            SubscriptionMatchedStatus s1, s2, s3;
            w_image->get_publication_matched_status(p1);
            w_instr->get_publication_matched_status(p2);
            r_twist->get_subscription_matched_status(s1);
            r_grip->get_subscription_matched_status(s2);
            r_action->get_subscription_matched_status(s3);
            if (p1.current_count > 0 && p2.current_count > 0 && s1.current_count > 0 && s2.current_count > 0 &&
                s3.current_count > 0)
                break;
            if (now_s() > deadline) fail("no match with the node within 20 s");
            sleep_ms(10);
        }
        sleep_ms(300);  // the remote side may not have matched our writers yet
        poll();
    }

    template <class T>
    static void drain(DataReader* r, std::vector<Received<T>>& out) {
        T m;
        SampleInfo info;
        while (r->take_next_sample(&m, &info) == ReturnCode_t::RETCODE_OK) {
            if (info.valid_data) out.push_back({now_s(), m});
        }
    }

    void poll() {
        drain(r_twist, twists);
        drain(r_grip, grippers);
        drain(r_action, actions);
    }

    size_t count_nonzero() const {
        size_t n = 0;
        for (const auto& t : twists) n += !is_zero(t.msg);
        return n;
    }

    sen::Image_ make_image(const std::vector<std::string>& a) {
        sen::Image_ m;
        m.header().stamp().sec(static_cast<int32_t>(std::time(nullptr)));
        m.header().frame_id("camera");
        m.encoding(a[0]);
        m.width(static_cast<uint32_t>(std::stoul(a[1])));
        m.height(static_cast<uint32_t>(std::stoul(a[2])));
        m.step(static_cast<uint32_t>(std::stoul(a[3])));
        m.is_bigendian(0);
        m.data(load_src(a[4]));
        return m;
    }

    void send_image(sen::Image_& m) {
        if (!w_image->write(&m)) fail("image write failed");
        last_frame_sent = now_s();
    }

    static void pf(double v) { std::printf(" %.17g", v); }

    void image_expect(sen::Image_& m) {
        for (int retries = 0; retries <= 3; ++retries) {
            size_t n_t = count_nonzero(), n_g = grippers.size(), n_a = actions.size();
            double t0 = now_s();
            send_image(m);
            while (now_s() - t0 < timeout_s) {
                poll();
                if (count_nonzero() > n_t && grippers.size() > n_g && actions.size() > n_a) {
                    size_t k = 0, idx = 0;
                    for (size_t i = 0; i < twists.size(); ++i) {
                        if (!is_zero(twists[i].msg)) {
                            if (k == n_t) { idx = i; break; }
                            ++k;
                        }
                    }
                    const auto& tw = twists[idx].msg;
                    last_action_twist_idx = static_cast<long>(twists.size()) - 1;
                    const auto& l = tw.twist().linear();
                    const auto& an = tw.twist().angular();
                    std::printf("action %d retries %d rtt_ms %.3f twist", n_action, retries, (actions[n_a].t - t0) * 1e3);
                    pf(l.x()); pf(l.y()); pf(l.z()); pf(an.x()); pf(an.y()); pf(an.z());
                    std::printf(" stamp %d %u frame %s gripper", tw.header().stamp().sec(), tw.header().stamp().nanosec(),
                                tw.header().frame_id().empty() ? "-" : tw.header().frame_id().c_str());
                    pf(grippers[n_g].msg.data());
                    const auto& raw = actions[n_a].msg.data();
                    std::printf(" raw %zu", raw.size());
                    for (float v : raw) pf(static_cast<double>(v));
                    std::printf("\n");
                    std::fflush(stdout);
                    ++n_action;
                    return;
                }
                sleep_ms(0.5);
            }
        }
        fail("no response to frame " + std::to_string(n_action));
    }

    void image_none(sen::Image_& m, int ms) {
        size_t n_a = actions.size(), n_t = twists.size();
        send_image(m);
        double t0 = last_frame_sent;
        while (now_s() - t0 < ms / 1e3) {
            poll();
            sleep_ms(2);
        }
        double zero_ms = -1;
        for (size_t i = n_t; i < twists.size(); ++i) {
            if (is_zero(twists[i].msg)) {
                zero_ms = (twists[i].t - t0) * 1e3;
                break;
            }
        }
        std::printf("none %d %s zero_ms %.3f\n", n_none++, actions.size() == n_a ? "ok" : "got_action", zero_ms);
        std::fflush(stdout);
    }

    void watchdog(int max_ms) {
        size_t start = static_cast<size_t>(last_action_twist_idx + 1);
        double deadline = now_s() + max_ms / 1e3;
        while (now_s() < deadline) {
            poll();
            for (size_t i = start; i < twists.size(); ++i) {
                if (is_zero(twists[i].msg)) {
                    std::printf("watchdog_ms %.3f\n", (twists[i].t - last_frame_sent) * 1e3);
                    std::fflush(stdout);
                    return;
                }
            }
            sleep_ms(1);
        }
        fail("no zero twist within " + std::to_string(max_ms) + " ms after the last frame");
    }

    ~Peer() {
        if (dp) {
            dp->delete_contained_entities();
            DomainParticipantFactory::get_instance()->delete_participant(dp);
        }
    }
};

int main(int argc, char** argv) {
    if (argc != 3) fail("usage: fastdds_peer DOMAIN SCRIPT");
    std::ifstream script(argv[2]);
    if (!script) fail(std::string("cannot read ") + argv[2]);
    Peer peer(std::atoi(argv[1]));
    std::string line;
    while (std::getline(script, line)) {
        if (line.empty() || line[0] == '#') continue;
        std::string cmd = line.substr(0, line.find(' '));
        std::string rest = line.size() > cmd.size() ? line.substr(cmd.size() + 1) : "";
        std::istringstream is(rest);
        std::vector<std::string> a;
        for (std::string w; is >> w;) a.push_back(w);
        if (cmd == "topic") {
            peer.topics[a.at(0)] = a.at(1);
        } else if (cmd == "image_qos") {
            peer.image_reliable = a.at(0) == "reliable";
        } else if (cmd == "timeout_ms") {
            peer.timeout_s = std::stod(a.at(0)) / 1e3;
        } else if (cmd == "connect") {
            peer.connect();
            std::printf("connected\n");
            std::fflush(stdout);
        } else if (cmd == "instruction") {
            stdm::String_ m;
            m.data(rest);
            if (!peer.w_instr->write(&m)) fail("instruction write failed");
        } else if (cmd == "image") {
            if (a.size() < 6) fail("bad image step: " + line);
            sen::Image_ m = peer.make_image(a);
            if (a[5] == "expect") peer.image_expect(m);
            else peer.image_none(m, std::stoi(a.at(6)));
        } else if (cmd == "sleep") {
            double end = now_s() + std::stod(a.at(0)) / 1e3;
            while (now_s() < end) {
                peer.poll();
                sleep_ms(2);
            }
        } else if (cmd == "watchdog") {
            peer.watchdog(std::stoi(a.at(0)));
        } else {
            fail("unknown step " + cmd);
        }
    }
    std::printf("done\n");
    std::fflush(stdout);
    return 0;
}
