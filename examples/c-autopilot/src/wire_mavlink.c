/* The MAVLink 2 wire (docs/wire-contract.md, "MAVLink 2"): a UDP socket sending to the plant's
 * address only, binding to the first plant heartbeat from there, the packet sequence tracked per
 * sender and address, signing by the MAVLink C library when a key is given. */
#define _POSIX_C_SOURCE 200809L

#include "wire_mavlink.h"

#include <arpa/inet.h>
#include <math.h>
#include <netinet/in.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include "common/mavlink.h"
#include "counter.h"
#include "signing.h"

#define MAX_STREAMS 256 /* as protocols/mavlink_codec.py: a flood of forged senders stays bounded */
#define PLANT_CHANNEL MAVLINK_COMM_0
#define TX_CHANNEL MAVLINK_COMM_1

typedef struct { /* one sender's packet sequence, per (system, component, address) */
    uint8_t system_id, component_id;
    struct sockaddr_in from;
    counter_check check;
} stream;

typedef struct {
    struct sockaddr_in plant;
    int bound;
    uint8_t peer_system, peer_component;
    stream streams[MAX_STREAMS];
    int n_streams;
} mavlink_wire;

static mavlink_wire the_wire;

static void send_message(node *n, mavlink_message_t *msg) {
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t len = mavlink_msg_to_send_buffer(buf, msg);
    n->tx++;
    (void)sendto(n->wire.fd, buf, len, 0, (struct sockaddr *)&the_wire.plant, sizeof the_wire.plant);
}

static void send_heartbeat(node *n, int mode, int health) {
    static const uint8_t status_of_mode[] = {MAV_STATE_BOOT, MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL,
                                             MAV_STATE_POWEROFF};
    uint8_t status = status_of_mode[mode];
    if (health == RIG_HEALTH_FAULT)
        status = MAV_STATE_EMERGENCY;
    else if (health == RIG_HEALTH_DEGRADED)
        status = MAV_STATE_CRITICAL;
    mavlink_message_t msg;
    mavlink_msg_heartbeat_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg,
                                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_GENERIC,
                                    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_HIL_ENABLED, (uint32_t)mode,
                                    status);
    send_message(n, &msg);
}

static void send_counters(node *n) {
    mavlink_message_t msg; /* SYS_STATUS: rx accepted, tx (this one included), rejected, mod 2^16 */
    mavlink_msg_sys_status_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg, 0, 0, 0, 0, 0, -1,
                                     -1, 0, (uint16_t)n->rejected, (uint16_t)n->rx, (uint16_t)(n->tx + 1), 0, 0, 0,
                                     0, 0);
    send_message(n, &msg);
}

static void send_command(node *n, uint64_t seq, uint64_t time_us, const double deltas_rad[3], int flags,
                         uint32_t compute_us) {
    (void)seq, (void)flags; /* MAVLink carries neither: the time echoes the state, no flags */
    float controls[16] = {0};
    for (int ch = 0; ch < 3; ch++)
        controls[ch] = (float)(deltas_rad[ch] / n->full_scale_rad);
    controls[RIG_COMPUTE_TIME_CHANNEL] = (float)((double)compute_us * 1e-6);
    mavlink_message_t msg;
    mavlink_msg_hil_actuator_controls_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg, time_us,
                                                controls, MAV_MODE_FLAG_HIL_ENABLED, 0);
    send_message(n, &msg);
}

static void send_parameter(node *n, int index, double value) {
    mavlink_message_t msg;
    char id[16];
    memset(id, 0, sizeof id);
    memcpy(id, n->params.names[index], strnlen(n->params.names[index], sizeof id));
    mavlink_msg_param_value_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg, id, (float)value,
                                      MAV_PARAM_TYPE_REAL32, (uint16_t)n->params.n, (uint16_t)index);
    send_message(n, &msg);
}

/* (phi, psi, theta) of a quaternion, as docs/wire-contract.md writes it; -1 if it is none. */
static int quaternion_to_euler(const float q[4], double *phi, double *psi, double *theta) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double norm = sqrt(w * w + x * x + y * y + z * z);
    if (!isfinite(norm) || norm < 1e-6)
        return -1;
    w = w / norm, x = x / norm, y = y / norm, z = z / norm;
    *theta = atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
    double s = 2.0 * (w * y - z * x);
    *psi = asin(s < -1.0 ? -1.0 : (s > 1.0 ? 1.0 : s));
    *phi = atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y));
    return 0;
}

static int beyond(double limit, double a, double b, double c) {
    return fabs(a) > limit || fabs(b) > limit || fabs(c) > limit;
}

/* Packet sequence per sender and address: duplicates and late packets refused; a sender that
 * restarted is followed after three packets in a row that advance by one. */
static int sequence_ok(const mavlink_message_t *msg, const struct sockaddr_in *from) {
    mavlink_wire *w = &the_wire;
    stream *st = NULL;
    for (int i = 0; i < w->n_streams; i++) {
        stream *c = &w->streams[i];
        if (c->system_id == msg->sysid && c->component_id == msg->compid && c->from.sin_port == from->sin_port &&
            c->from.sin_addr.s_addr == from->sin_addr.s_addr)
            st = c;
    }
    if (st == NULL) {
        if (w->n_streams == MAX_STREAMS) { /* a flood of forged addresses stays bounded */
            memmove(&w->streams[0], &w->streams[1], (MAX_STREAMS - 1) * sizeof w->streams[0]);
            w->n_streams--;
        }
        st = &w->streams[w->n_streams++];
        memset(st, 0, sizeof *st);
        st->system_id = msg->sysid, st->component_id = msg->compid, st->from = *from;
        st->check.modulus = 256, st->check.max_jump = 128;
    }
    return counter_ok(&st->check, msg->seq);
}

/* Who may be obeyed: the first plant heartbeat from the address this end sends to binds. */
static int admitted(const mavlink_message_t *msg, const struct sockaddr_in *from) {
    mavlink_wire *w = &the_wire;
    int from_plant = from->sin_addr.s_addr == w->plant.sin_addr.s_addr && from->sin_port == w->plant.sin_port;
    if (w->bound && msg->sysid == w->peer_system && msg->compid == w->peer_component && from_plant)
        return 1;
    if (msg->msgid == MAVLINK_MSG_ID_HEARTBEAT && !w->bound && msg->sysid != RIG_AUTOPILOT_SYSTEM_ID && from_plant) {
        w->bound = 1, w->peer_system = msg->sysid, w->peer_component = msg->compid;
        return 1;
    }
    return 0;
}

static void on_state(node *n, const mavlink_message_t *msg) {
    mavlink_hil_state_quaternion_t s;
    mavlink_msg_hil_state_quaternion_decode(msg, &s);
    double phi, psi, theta;
    if (!n->announced || quaternion_to_euler(s.attitude_quaternion, &phi, &psi, &theta) != 0 ||
        !isfinite(s.rollspeed) || !isfinite(s.pitchspeed) || !isfinite(s.yawspeed) ||
        beyond(RIG_MAX_ABS_ANGLE_RAD, phi, psi, theta) ||
        beyond(RIG_MAX_ABS_RATE_RAD_S, s.rollspeed, s.pitchspeed, s.yawspeed)) {
        n->rejected++;
        return;
    }
    double seq = nearbyint((double)s.time_usec * n->rate_hz / 1e6);
    if (!(seq < 9.2e18)) { /* an absurd announced rate: no sample index this build can hold */
        n->rejected++;
        return;
    }
    n->rx++;
    double angles[3] = {theta, psi, phi}; /* the channels' order: pitch, yaw, roll */
    node_on_state(n, (uint64_t)seq, s.time_usec, angles);
}

static int used(const mavlink_message_t *msg) {
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
    case MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
    case MAVLINK_MSG_ID_HEARTBEAT:
    case MAVLINK_MSG_ID_SYS_STATUS:
        return 1;
    case MAVLINK_MSG_ID_DEBUG_VECT: {
        char name[10];
        mavlink_msg_debug_vect_get_name(msg, name);
        return strncmp(name, RIG_ANNOUNCE_NAME, sizeof name) == 0;
    }
    default:
        return 0;
    }
}

/* 1: the plant said the run is over and this process should exit. */
static int on_message(node *n, const mavlink_message_t *msg, const struct sockaddr_in *from) {
    if (!sequence_ok(msg, from)) {
        n->rejected++;
        return 0;
    }
    if (msg->msgid == MAVLINK_MSG_ID_HEARTBEAT && mavlink_msg_heartbeat_get_type(msg) != MAV_TYPE_ROCKET)
        return 0; /* not a plant's: ignored */
    if (!used(msg))
        return 0; /* valid traffic this autopilot does not use, from anyone: ignored, not refused */
    if (!admitted(msg, from)) {
        n->rejected++; /* unexpected_sender */
        return 0;
    }
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
        on_state(n, msg);
        break;
    case MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: {
        mavlink_set_attitude_target_t t;
        mavlink_msg_set_attitude_target_decode(msg, &t);
        double roll, yaw, pitch;
        if (quaternion_to_euler(t.q, &roll, &yaw, &pitch) != 0 || beyond(RIG_MAX_ABS_ANGLE_RAD, roll, yaw, pitch)) {
            n->rejected++;
            break;
        }
        n->rx++;
        guidance g = {pitch, yaw, roll, (uint64_t)t.time_boot_ms * 1000};
        node_on_guidance(n, g);
        break;
    }
    case MAVLINK_MSG_ID_DEBUG_VECT: {
        mavlink_debug_vect_t d;
        mavlink_msg_debug_vect_decode(msg, &d);
        if (strncmp(d.name, RIG_ANNOUNCE_NAME, sizeof d.name) != 0)
            break;
        if (!isfinite(d.x) || !isfinite(d.y) || !(d.x > 0.0f && d.y > 0.0f)) {
            n->rejected++;
            break;
        }
        n->rx++;
        node_on_announcement(n, d.x, d.y);
        break;
    }
    case MAVLINK_MSG_ID_HEARTBEAT: {
        uint32_t mode = mavlink_msg_heartbeat_get_custom_mode(msg);
        if (mode > RIG_MODE_STOPPED) {
            n->rejected++;
            break;
        }
        n->rx++;
        return node_on_plant_mode(n, (int)mode);
    }
    case MAVLINK_MSG_ID_SYS_STATUS:
        n->rx++;
        break;
    default:
        break; /* valid traffic this autopilot does not use: ignored */
    }
    return 0;
}

static int receive(node *n) {
    static uint8_t buf[65536];
    struct sockaddr_in from;
    socklen_t from_len = sizeof from;
    ssize_t len = recvfrom(n->wire.fd, buf, sizeof buf, 0, (struct sockaddr *)&from, &from_len);
    if (len <= 0)
        return 0;
    if (buf[0] != MAVLINK_STX && buf[0] != MAVLINK_STX_MAVLINK1)
        n->rejected++; /* garbage before (or instead of) a packet */
    mavlink_message_t msg;
    mavlink_status_t status;
    int stop = 0;
    for (ssize_t i = 0; i < len && !stop; i++) {
        uint8_t got = mavlink_frame_char(PLANT_CHANNEL, buf[i], &msg, &status);
        if (got == MAVLINK_FRAMING_OK)
            stop = on_message(n, &msg, &from);
        else if (got != MAVLINK_FRAMING_INCOMPLETE)
            n->rejected++; /* bad CRC or signature */
    }
    mavlink_status_t *s = mavlink_get_channel_status(PLANT_CHANNEL);
    if (s->parse_state != MAVLINK_PARSE_STATE_IDLE) { /* a packet cut off at the datagram's end */
        n->rejected++;
        s->parse_state = MAVLINK_PARSE_STATE_IDLE;
    }
    return stop;
}

int wire_mavlink_open(node *n, const char *url, int no_signing, const char *key_file, char *why, size_t why_len) {
    char host[64];
    int port;
    mavlink_wire *w = &the_wire;
    memset(w, 0, sizeof *w);
    if (sscanf(url, "udpout:%63[^:]:%d", host, &port) != 2 || port <= 0 || port > 65535) {
        snprintf(why, why_len, "--mavlink: expected udpout:IPV4:PORT, got %s", url);
        return -1;
    }
    w->plant.sin_family = AF_INET;
    w->plant.sin_port = htons((uint16_t)port);
    if (inet_pton(AF_INET, strcmp(host, "localhost") == 0 ? "127.0.0.1" : host, &w->plant.sin_addr) != 1) {
        snprintf(why, why_len, "--mavlink: %s is not an IPv4 address", host);
        return -1;
    }
    uint8_t key[32];
    int keyed = no_signing ? 0 : signing_key(key_file, key, why, why_len);
    if (keyed < 0)
        return -1;
    if (keyed) { /* the plant link only: a ground station's link stays unsigned, as MAVProxy's default */
        mavlink_status_t *rx[1] = {mavlink_get_channel_status(PLANT_CHANNEL)};
        signing_start(key, mavlink_get_channel_status(TX_CHANNEL), rx, 1);
        n->wire.signed_link = 1;
    }
    n->wire.fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (n->wire.fd < 0) {
        snprintf(why, why_len, "cannot open a UDP socket");
        return -1;
    }
    n->wire.name = "mavlink";
    n->wire.send_heartbeat = send_heartbeat;
    n->wire.send_counters = send_counters;
    n->wire.send_command = send_command;
    n->wire.send_parameter = send_parameter;
    n->wire.receive = receive;
    n->wire.state = w;
    return 0;
}
