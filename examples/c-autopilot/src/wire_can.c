/* The CAN wire (docs/wire-contract.md, "CAN" and "CAN, beyond the DBC"): a SocketCAN raw socket,
 * frames packed and unpacked by the code cantools generates from protocols/hil.dbc (build/hil.c),
 * byte 0 the CRC-8/AUTOSAR over the id and bytes 1-7, the low nibble of byte 1 the alive counter,
 * a sample's frames assembled by their 8-bit Seq, which is unwrapped into the sample index. */
#define _DEFAULT_SOURCE

#include "wire_can.h"

#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <math.h>
#include <net/if.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include "counter.h"
#include "hil.h"

#define COUNTER_MODULUS 16
#define MAX_COUNTER_JUMP 7
#define N_IDS 0x200 /* every id of the DBC is below */
#define SEQ_MODULUS 256

enum { ATTITUDE = 1, ROLL = 2, RATES = 4, ALL_STATE_FRAMES = 7 };

typedef struct {
    counter_check rx[N_IDS];
    uint8_t tx_counter[N_IDS];
    int tx_started[N_IDS];
    /* the state sample being assembled */
    int open;
    uint8_t seq8;
    int frames;
    double theta, psi, phi, wx, wy, wz;
    /* the sample index: Seq unwrapped */
    int has_full_seq;
    uint64_t full_seq;
} can_wire;

static can_wire the_wire;

/* CRC-8/AUTOSAR: polynomial 0x2F, init 0xFF, xor-out 0xFF, not reflected. */
static uint8_t crc8_autosar(const uint8_t *data, size_t n) {
    uint8_t crc = 0xFF;
    for (size_t i = 0; i < n; i++) {
        crc ^= data[i];
        for (int b = 0; b < 8; b++)
            crc = (uint8_t)(crc & 0x80 ? (crc << 1) ^ 0x2F : crc << 1);
    }
    return crc ^ 0xFF;
}

static uint8_t frame_crc(uint32_t id, const uint8_t data[8]) {
    uint8_t buf[9] = {(uint8_t)(id & 0xFF), (uint8_t)((id >> 8) & 0xFF)};
    memcpy(buf + 2, data + 1, 7);
    return crc8_autosar(buf, 9);
}

static void send_frame(node *n, uint32_t id, uint8_t data[8]) {
    can_wire *w = &the_wire;
    w->tx_counter[id] = w->tx_started[id] ? (uint8_t)((w->tx_counter[id] + 1) % COUNTER_MODULUS) : 0;
    w->tx_started[id] = 1;
    data[1] = (uint8_t)((data[1] & 0xF0) | w->tx_counter[id]);
    data[0] = frame_crc(id, data);
    struct can_frame f;
    memset(&f, 0, sizeof f);
    f.can_id = id;
    f.can_dlc = 8;
    memcpy(f.data, data, 8);
    (void)write(n->wire.fd, &f, sizeof f);
}

static void send_heartbeat(node *n, int mode, int health) {
    struct hil_ap_status_t s = {0};
    s.mode = (uint8_t)mode;
    s.health = (uint8_t)health;
    uint8_t data[8];
    hil_ap_status_pack(data, &s, sizeof data);
    n->tx++; /* messages, as the Python link counts them (a command is two frames) */
    send_frame(n, HIL_AP_STATUS_FRAME_ID, data);
}

static void send_counters(node *n) {
    struct hil_ap_counters_t c = {0};
    c.tx_count = (uint16_t)(n->tx + 1);
    c.rx_count = (uint16_t)n->rx;
    c.rejected_count = (uint16_t)n->rejected;
    uint8_t data[8];
    hil_ap_counters_pack(data, &c, sizeof data);
    n->tx++;
    send_frame(n, HIL_AP_COUNTERS_FRAME_ID, data);
}

/* The wire value of a deflection: the nearest 2^-10 rad step (half to even, as Python rounds),
 * but toward zero where that step lies beyond the announced full scale. */
static double quantise(double rad, double full_scale_rad) {
    double step = hil_ap_swing_a_delta_theta_decode(1);
    double q = nearbyint(rad / step) * step;
    if (fabs(q) > full_scale_rad && full_scale_rad >= fabs(rad))
        q = trunc(rad / step) * step;
    return q;
}

/* Clip to the DBC's range; 1 if it had to. */
static int clip(double *v, double lo, double hi) {
    if (*v < lo) {
        *v = lo;
        return 1;
    }
    if (*v > hi) {
        *v = hi;
        return 1;
    }
    return 0;
}

static void send_command(node *n, uint64_t seq, uint64_t time_us, const double deltas_rad[3], int flags,
                         uint32_t compute_us) {
    (void)time_us; /* CAN echoes the state's Seq */
    double d[3], lo = hil_ap_swing_a_delta_theta_decode(-(1 << 19)), hi = hil_ap_swing_a_delta_theta_decode((1 << 19) - 1);
    double compute = (double)compute_us;
    int clipped = 0;
    for (int ch = 0; ch < 3; ch++) {
        d[ch] = quantise(deltas_rad[ch], n->full_scale_rad);
        clipped |= clip(&d[ch], lo, hi);
    }
    clipped |= clip(&compute, 0.0, 1048575.0);
    struct hil_ap_swing_a_t a = {0};
    a.seq = (uint8_t)(seq % SEQ_MODULUS);
    a.flags = (uint8_t)((flags | (clipped ? RIG_COMMAND_CLIPPED : 0)) & 0xF);
    a.delta_theta = hil_ap_swing_a_delta_theta_encode(d[0]);
    a.delta_psi = hil_ap_swing_a_delta_psi_encode(d[1]);
    struct hil_ap_swing_b_t b = {0};
    b.seq = a.seq;
    b.delta_phi = hil_ap_swing_b_delta_phi_encode(d[2]);
    b.compute_time = hil_ap_swing_b_compute_time_encode(compute);
    uint8_t data[8];
    hil_ap_swing_a_pack(data, &a, sizeof data);
    n->tx++;
    send_frame(n, HIL_AP_SWING_A_FRAME_ID, data);
    hil_ap_swing_b_pack(data, &b, sizeof data);
    send_frame(n, HIL_AP_SWING_B_FRAME_ID, data);
}

static uint64_t unwrap(can_wire *w, uint8_t seq8) {
    if (!w->has_full_seq) {
        w->has_full_seq = 1;
        w->full_seq = seq8;
    } else {
        w->full_seq += (uint64_t)((seq8 - (int)(w->full_seq % SEQ_MODULUS) + SEQ_MODULUS) % SEQ_MODULUS);
    }
    return w->full_seq;
}

static int beyond(double limit, double a, double b, double c) {
    return !isfinite(a) || !isfinite(b) || !isfinite(c) || fabs(a) > limit || fabs(b) > limit || fabs(c) > limit;
}

/* One state frame into the sample of its Seq; the state when the sample is complete. */
static void on_state_frame(node *n, int which, uint8_t seq8, const double v[2]) {
    can_wire *w = &the_wire;
    if (w->open && w->seq8 != seq8) {
        n->rejected++; /* incomplete_sample: the open one lacks a frame */
        w->open = 0;
    }
    if (!w->open) {
        w->open = 1, w->seq8 = seq8, w->frames = 0;
    }
    if (w->frames & which) {
        n->rejected++; /* duplicate: the same frame twice in one sample */
        w->open = 0;
        return;
    }
    w->frames |= which;
    if (which == ATTITUDE)
        w->theta = v[0], w->psi = v[1];
    else if (which == ROLL)
        w->phi = v[0], w->wx = v[1];
    else
        w->wy = v[0], w->wz = v[1];
    if (w->frames != ALL_STATE_FRAMES)
        return;
    w->open = 0;
    if (!n->announced) {
        n->rejected++; /* awaiting_announcement: no rate yet */
        return;
    }
    uint64_t seq = unwrap(w, seq8);
    if (beyond(RIG_MAX_ABS_ANGLE_RAD, w->phi, w->psi, w->theta) || beyond(RIG_MAX_ABS_RATE_RAD_S, w->wx, w->wy, w->wz)) {
        n->rejected++;
        return;
    }
    n->rx++;
    double angles[3] = {w->theta, w->psi, w->phi}; /* the channels' order: pitch, yaw, roll */
    node_on_state(n, seq, (uint64_t)nearbyint((double)seq * 1e6 / n->rate_hz), angles);
}

/* 1: the plant said the run is over and this process should exit. */
static int on_status(node *n, const uint8_t data[8]) {
    can_wire *w = &the_wire;
    struct hil_plant_status_t s;
    hil_plant_status_unpack(&s, data, 8);
    double full_scale = hil_plant_status_swing_full_scale_decode(s.swing_full_scale);
    if (s.mode > RIG_MODE_STOPPED || s.health > RIG_HEALTH_FAULT || s.rate_hz < 1 || !isfinite(full_scale) ||
        full_scale < 0.0 || full_scale > 1e6) { /* beyond the DBC's ranges */
        n->rejected++;
        return 0;
    }
    if (s.mode == RIG_MODE_INIT || s.mode == RIG_MODE_WAITING || s.mode == RIG_MODE_STOPPED) {
        /* No run going on: the next run's samples count from 0 again, and a plant that said it
         * stops restarts its alive counters (its status frame's own check is kept otherwise). */
        w->has_full_seq = 0;
        counter_check status = w->rx[HIL_PLANT_STATUS_FRAME_ID];
        memset(w->rx, 0, sizeof w->rx);
        if (s.mode != RIG_MODE_STOPPED)
            w->rx[HIL_PLANT_STATUS_FRAME_ID] = status;
    }
    if (!(full_scale > 0.0)) { /* refused after the run boundary is taken, as the Python codec does */
        n->rejected++;
        return 0;
    }
    n->rx += 2; /* a heartbeat and an announcement, as the Python link counts them */
    if (node_on_plant_mode(n, s.mode))
        return 1;
    node_on_announcement(n, full_scale, hil_plant_status_rate_hz_decode(s.rate_hz));
    return 0;
}

static int receive(node *n) {
    can_wire *w = &the_wire;
    struct can_frame f;
    ssize_t got = read(n->wire.fd, &f, sizeof f);
    if (got != (ssize_t)sizeof f)
        return 0;
    uint32_t id = f.can_id;
    if (id & CAN_ERR_FLAG) {
        n->rejected++; /* error_frame */
        return 0;
    }
    if (id & CAN_RTR_FLAG)
        return 0; /* a remote frame: ignored */
    if ((id & CAN_EFF_FLAG) || id >= N_IDS) {
        n->rejected++; /* unknown_id */
        return 0;
    }
    int known = id == HIL_PLANT_ATTITUDE_FRAME_ID || id == HIL_PLANT_ROLL_FRAME_ID || id == HIL_PLANT_RATES_FRAME_ID ||
                id == HIL_PLANT_GUIDANCE_FRAME_ID || id == HIL_PLANT_STATUS_FRAME_ID ||
                id == HIL_PLANT_COUNTERS_FRAME_ID;
    counter_check *alive = &w->rx[id];
    alive->modulus = COUNTER_MODULUS, alive->max_jump = MAX_COUNTER_JUMP;
    if (!known || f.can_dlc != 8 || f.data[0] != frame_crc(id, f.data) || !counter_ok(alive, f.data[1] & 0x0F)) {
        n->rejected++; /* unknown_id, unexpected_sender (an id this node sends), wrong_length, bad_crc, counter */
        return 0;
    }
    double v[2];
    switch (id) {
    case HIL_PLANT_ATTITUDE_FRAME_ID: {
        struct hil_plant_attitude_t s;
        hil_plant_attitude_unpack(&s, f.data, 8);
        v[0] = hil_plant_attitude_theta_decode(s.theta), v[1] = hil_plant_attitude_psi_decode(s.psi);
        on_state_frame(n, ATTITUDE, s.seq, v);
        break;
    }
    case HIL_PLANT_ROLL_FRAME_ID: {
        struct hil_plant_roll_t s;
        hil_plant_roll_unpack(&s, f.data, 8);
        v[0] = hil_plant_roll_phi_decode(s.phi), v[1] = hil_plant_roll_wx_decode(s.wx);
        on_state_frame(n, ROLL, s.seq, v);
        break;
    }
    case HIL_PLANT_RATES_FRAME_ID: {
        struct hil_plant_rates_t s;
        hil_plant_rates_unpack(&s, f.data, 8);
        v[0] = hil_plant_rates_wy_decode(s.wy), v[1] = hil_plant_rates_wz_decode(s.wz);
        on_state_frame(n, RATES, s.seq, v);
        break;
    }
    case HIL_PLANT_GUIDANCE_FRAME_ID: { /* no room for a time: applies from the next state read */
        struct hil_plant_guidance_t s;
        hil_plant_guidance_unpack(&s, f.data, 8);
        guidance g = {hil_plant_guidance_pitch_ref_decode(s.pitch_ref), hil_plant_guidance_yaw_ref_decode(s.yaw_ref),
                      hil_plant_guidance_roll_ref_decode(s.roll_ref), 0};
        n->rx++;
        node_on_guidance(n, g);
        break;
    }
    case HIL_PLANT_STATUS_FRAME_ID:
        return on_status(n, f.data);
    default: /* PLANT_COUNTERS */
        n->rx++;
        break;
    }
    return 0;
}

int wire_can_open(node *n, const char *interface, const char *channel, char *why, size_t why_len) {
    memset(&the_wire, 0, sizeof the_wire);
    if (strcmp(interface, "socketcan") != 0) {
        snprintf(why, why_len, "--can-interface: this build speaks socketcan only, not %s", interface);
        return -1;
    }
    int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0 && errno == EAFNOSUPPORT) {
        snprintf(why, why_len, "this kernel has no SocketCAN (AF_CAN): run in the project's VM (tools/vcan-vm) or on "
                 "a machine whose kernel has CAN");
        return -1;
    }
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "%s", channel);
    struct sockaddr_can at;
    memset(&at, 0, sizeof at);
    at.can_family = AF_CAN;
    if (fd < 0 || ioctl(fd, SIOCGIFINDEX, &ifr) < 0 ||
        (at.can_ifindex = ifr.ifr_ifindex, bind(fd, (struct sockaddr *)&at, sizeof at) < 0)) {
        snprintf(why, why_len, "cannot open SocketCAN channel %s (no such interface? `ip link add dev %s type vcan`)",
                 channel, channel);
        if (fd >= 0)
            close(fd);
        return -1;
    }
    n->wire.fd = fd;
    n->wire.name = "can";
    n->wire.send_heartbeat = send_heartbeat;
    n->wire.send_counters = send_counters;
    n->wire.send_command = send_command;
    n->wire.send_parameter = NULL; /* no frame for it in the DBC */
    n->wire.receive = receive;
    n->wire.state = &the_wire;
    return 0;
}
