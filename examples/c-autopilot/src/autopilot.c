/* The rig's autopilot in C99 on the MAVLink C library: written from docs/wire-contract.md.
 *
 *   c-autopilot [--transport mavlink] [--mavlink udpout:HOST:PORT] [--controller pd|fuzzy]
 *               [--params FILE] [--set NAME=VALUE ...] [--gcs udpin:HOST:PORT]
 *               [--signing-key-file FILE | --no-signing]   (else signed when $HIL_MAVLINK_KEY is set)
 *               [--stale-after-s S] [--max-runtime-s S] [--keep-running] [--summary-json FILE] [--quiet]
 *
 * It heartbeats as an autopilot, binds to the first plant heartbeat from the address it sends to,
 * answers every state once with the PD or the fuzzy PD of the paper (after the structural filters
 * its parameters give), reports FAILSAFE when states stop for --stale-after-s, and exits on the
 * plant's STOPPED (--keep-running: resets for the next run). With --gcs it answers the MAVLink
 * parameter protocol there (gcs.c). Exit 0 after a run, 2 on a usage error. */
#define _POSIX_C_SOURCE 200809L

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "common/mavlink.h"
#include "control.h"
#include "gcs.h"
#include "params.h"
#include "signing.h"

#define MAX_STREAMS 32
#define PLANT_CHANNEL MAVLINK_COMM_0
#define TX_CHANNEL MAVLINK_COMM_1

typedef struct { /* one sender's packet sequence, per (system, component, address) */
    uint8_t system_id, component_id;
    struct sockaddr_in from;
    int has_last, run_length, has_run;
    uint8_t last, run_last;
} stream;

typedef struct {
    int kind_fuzzy;
    controller_config config;
    channel_filter filters[3];
    pd_state pd[3];
    double fuzzy_previous_error[3];
} controller;

typedef struct {
    int fd;
    struct sockaddr_in plant;
    int bound;
    uint8_t peer_system, peer_component;
    stream streams[MAX_STREAMS];
    int n_streams;
    int announced;
    double full_scale_rad, rate_hz, designed_rate_hz;
    guidance_schedule guidance;
    param_set params;
    int params_changed; /* a PARAM_SET accepted: the new numbers act from the next state */
    int params_reported; /* this run's plant has been sent the parameter list */
    controller ctl;
    int mode, primed, has_last;
    uint64_t last_time_us;
    char filter_problem[200];
    double last_state_mono, next_heartbeat;
    unsigned long tx, rx, rejected;
    unsigned long answered, clipped, non_finite, unfiltered, failsafe_engaged;
    int quiet, keep_running;
    double stale_after_s;
    gcs_link gcs;
} node;

static volatile sig_atomic_t stop_signal = 0;
static void on_signal(int signum) { stop_signal = signum; }

static double monotonic_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int64_t monotonic_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static void say(const node *n, const char *text) {
    if (!n->quiet)
        fprintf(stderr, "c-autopilot: %s\n", text);
}

static void send_message(node *n, mavlink_message_t *msg) {
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t len = mavlink_msg_to_send_buffer(buf, msg);
    n->tx++;
    (void)sendto(n->fd, buf, len, 0, (struct sockaddr *)&n->plant, sizeof n->plant);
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

static void heartbeat(node *n, double now) {
    if (now < n->next_heartbeat)
        return;
    n->next_heartbeat = now + RIG_HEARTBEAT_PERIOD_S;
    send_heartbeat(n, n->mode, n->mode == RIG_MODE_FAILSAFE ? RIG_HEALTH_DEGRADED : RIG_HEALTH_OK);
    mavlink_message_t msg; /* SYS_STATUS: rx accepted, tx (this one included), rejected, mod 2^16 */
    mavlink_msg_sys_status_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg, 0, 0, 0, 0, 0, -1,
                                     -1, 0, (uint16_t)n->rejected, (uint16_t)n->rx, (uint16_t)(n->tx + 1), 0, 0, 0,
                                     0, 0);
    send_message(n, &msg);
}

/* Controllers and filters from rest, as a fresh process starts them (filters at rate_hz). */
static int controller_reset(node *n, double rate_hz) {
    controller *c = &n->ctl;
    char why[200];
    memset(c->pd, 0, sizeof c->pd);
    memset(c->fuzzy_previous_error, 0, sizeof c->fuzzy_previous_error);
    if (params_config(&n->params, &c->config, why, sizeof why) != 0 ||
        config_design(&c->config, rate_hz, c->filters, why, sizeof why) != 0) {
        snprintf(n->filter_problem, sizeof n->filter_problem, "%s", why);
        return -1;
    }
    n->filter_problem[0] = '\0';
    n->designed_rate_hz = rate_hz;
    return 0;
}

/* A PARAM_SET's numbers at a period boundary: the laws' states carry on, the filters keep
 * their states with the new coefficients. */
static void controller_retune(node *n) {
    controller *c = &n->ctl;
    channel_filter designed[3];
    char why[200];
    controller_config config;
    if (params_config(&n->params, &config, why, sizeof why) != 0 ||
        config_design(&config, n->designed_rate_hz, designed, why, sizeof why) != 0)
        return; /* params_set checked it: cannot happen */
    c->config = config;
    for (int ch = 0; ch < 3; ch++)
        memcpy(c->filters[ch].sos, designed[ch].sos, sizeof designed[ch].sos);
}

/* With a ground station: the parameters as PARAM_VALUE on the plant link, so the plant's recording
 * holds them (all at a run's announcement; each change just before the first answer it acts on). */
static void report_param(node *n, int index, double value) {
    mavlink_message_t msg;
    char id[16];
    memset(id, 0, sizeof id);
    memcpy(id, n->params.names[index], strnlen(n->params.names[index], sizeof id));
    mavlink_msg_param_value_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg, id, (float)value,
                                      MAV_PARAM_TYPE_REAL32, (uint16_t)n->params.n, (uint16_t)index);
    send_message(n, &msg);
}

static void report_changes(node *n) {
    for (int i = 0; i < n->gcs.n_pending; i++)
        report_param(n, n->gcs.pending_index[i], n->gcs.pending_new[i]);
    n->gcs.n_pending = 0;
}

static void controller_prime(controller *c, const double reference[3], const double angles[3]) {
    for (int ch = 0; ch < 3; ch++) {
        filter_settle(&c->filters[ch], angles[ch]);
        pd_prime(&c->pd[ch], reference[ch], angles[ch]);
        c->fuzzy_previous_error[ch] = angles[ch] - reference[ch];
    }
}

static double controller_step(controller *c, int ch, double reference, double angle, double dt_s) {
    double sensed = filter_step(&c->filters[ch], angle);
    if (c->kind_fuzzy)
        return fuzzy_law(&c->config.fuzzy, &c->fuzzy_previous_error[ch], reference, sensed, dt_s);
    return pd_law(&c->config.pd, &c->pd[ch], reference, sensed, dt_s);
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

static void answer(node *n, const mavlink_hil_state_quaternion_t *s, uint64_t seq, const double angles[3]) {
    if (n->filter_problem[0]) {
        n->unfiltered++;
        return;
    }
    const guidance *g = guidance_at(&n->guidance, s->time_usec);
    double reference[3] = {g->pitch_rad, g->yaw_rad, g->roll_rad};
    if (n->params_changed) {
        controller_retune(n);
        n->params_changed = 0;
        report_changes(n);
    }
    if (!n->primed) {
        /* A run starts at rest on a zero reference, so sample 0 keeps the paper's derivative
         * kick; joining later (or after a failsafe) starts bumplessly. */
        if (seq != 0)
            controller_prime(&n->ctl, reference, angles);
        n->primed = 1;
    }
    double dt = n->has_last && s->time_usec > n->last_time_us ? (double)(s->time_usec - n->last_time_us) * 1e-6
                                                              : 1.0 / n->rate_hz;
    int64_t t0 = monotonic_ns();
    double deltas[3];
    for (int ch = 0; ch < 3; ch++)
        deltas[ch] = controller_step(&n->ctl, ch, reference[ch], angles[ch], dt);
    int64_t compute_ns = monotonic_ns() - t0;
    n->has_last = 1;
    n->last_time_us = s->time_usec;
    if (!isfinite(deltas[0]) || !isfinite(deltas[1]) || !isfinite(deltas[2])) {
        /* Clipping would turn a NaN into full deflection: send nothing, the plant's watchdog sees it. */
        if (n->non_finite++ == 0) {
            char text[160];
            snprintf(text, sizeof text, "controller output is not finite: state %llu left unanswered",
                     (unsigned long long)seq);
            say(n, text);
        }
        return;
    }
    float controls[16] = {0};
    double fs = n->full_scale_rad;
    int clipped = 0;
    for (int ch = 0; ch < 3; ch++) {
        double d = deltas[ch] > fs ? fs : (deltas[ch] < -fs ? -fs : deltas[ch]);
        clipped |= d != deltas[ch];
        controls[ch] = (float)(d / fs);
    }
    n->clipped += clipped;
    controls[RIG_COMPUTE_TIME_CHANNEL] = (float)((double)(compute_ns / 1000) * 1e-6);
    mavlink_message_t msg;
    mavlink_msg_hil_actuator_controls_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, TX_CHANNEL, &msg,
                                                s->time_usec, controls, MAV_MODE_FLAG_HIL_ENABLED, 0);
    send_message(n, &msg);
    n->answered++;
}

static void new_run(node *n) {
    if (!n->has_last)
        return;
    controller_reset(n, n->designed_rate_hz);
    n->has_last = 0;
    n->guidance.n = 0; /* the next run's plant sends its own */
    n->primed = 0;
    n->params_reported = 0;
    say(n, "the plant's run ended: controllers reset for the next run");
}

/* Packet sequence per sender and address: duplicates and late packets refused; a sender that
 * restarted is followed after three packets in a row that advance by one. */
static int sequence_ok(node *n, const mavlink_message_t *msg, const struct sockaddr_in *from) {
    stream *st = NULL;
    for (int i = 0; i < n->n_streams; i++) {
        stream *c = &n->streams[i];
        if (c->system_id == msg->sysid && c->component_id == msg->compid && c->from.sin_port == from->sin_port &&
            c->from.sin_addr.s_addr == from->sin_addr.s_addr)
            st = c;
    }
    if (st == NULL) {
        if (n->n_streams == MAX_STREAMS) { /* a flood of forged addresses stays bounded */
            memmove(&n->streams[0], &n->streams[1], (MAX_STREAMS - 1) * sizeof n->streams[0]);
            n->n_streams--;
        }
        st = &n->streams[n->n_streams++];
        memset(st, 0, sizeof *st);
        st->system_id = msg->sysid, st->component_id = msg->compid, st->from = *from;
    }
    uint8_t seq = msg->seq;
    if (!st->has_last) {
        st->has_last = 1, st->last = seq;
        return 1;
    }
    uint8_t delta = (uint8_t)(seq - st->last);
    if (delta >= 1 && delta <= 128) {
        st->last = seq, st->run_length = 0;
        return 1;
    }
    if (st->has_run && st->run_length && (uint8_t)(seq - st->run_last) == 1)
        st->run_length++;
    else
        st->run_length = 1;
    st->has_run = 1, st->run_last = seq;
    if (st->run_length >= RIG_SEQUENCE_RESYNC_AFTER) {
        st->last = seq, st->run_length = 0;
        return 1;
    }
    return 0;
}

/* Who may be obeyed: the first plant heartbeat from the address this end sends to binds. */
static int admitted(node *n, const mavlink_message_t *msg, const struct sockaddr_in *from) {
    if (n->bound && msg->sysid == n->peer_system && msg->compid == n->peer_component &&
        from->sin_addr.s_addr == n->plant.sin_addr.s_addr && from->sin_port == n->plant.sin_port)
        return 1;
    if (msg->msgid == MAVLINK_MSG_ID_HEARTBEAT && !n->bound && msg->sysid != RIG_AUTOPILOT_SYSTEM_ID &&
        from->sin_addr.s_addr == n->plant.sin_addr.s_addr && from->sin_port == n->plant.sin_port) {
        n->bound = 1, n->peer_system = msg->sysid, n->peer_component = msg->compid;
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
    n->rx++;
    if (guidance_at(&n->guidance, s.time_usec) == NULL)
        return; /* cannot answer before the plant said what to track */
    uint64_t seq = (uint64_t)nearbyint((double)s.time_usec * n->rate_hz / 1e6);
    if (n->mode != RIG_MODE_RUNNING) {
        if (n->mode == RIG_MODE_FAILSAFE)
            say(n, "attitude back, RUNNING");
        n->mode = RIG_MODE_RUNNING;
        n->next_heartbeat = 0.0;
    }
    n->last_state_mono = monotonic_s();
    double angles[3] = {theta, psi, phi}; /* the channels' order: pitch, yaw, roll */
    answer(n, &s, seq, angles);
    heartbeat(n, n->last_state_mono); /* in the slack after the answer, never before it */
}

static void on_announcement(node *n, double full_scale_rad, double rate_hz) {
    n->full_scale_rad = full_scale_rad, n->rate_hz = rate_hz, n->announced = 1;
    if (n->gcs.fd > 0 && !n->params_reported) {
        for (int i = 0; i < n->params.n; i++)
            report_param(n, i, n->params.values[i]);
        n->params_reported = 1;
    }
    int active = n->ctl.config.n_sections[0] || n->ctl.config.n_sections[1] || n->ctl.config.n_sections[2];
    if (!active || (rate_hz == n->designed_rate_hz && !n->filter_problem[0]))
        return;
    char text[320];
    if (controller_reset(n, rate_hz) != 0) {
        snprintf(text, sizeof text, "the plant runs at %g Hz, where the structural filters cannot be designed: %s; "
                 "no state is answered", rate_hz, n->filter_problem);
        say(n, text);
        return;
    }
    n->primed = 0;
    snprintf(text, sizeof text, "structural filters designed for the plant's %g Hz", rate_hz);
    say(n, text);
}

/* 1: the plant said the run is over and this process should exit. */
static int on_message(node *n, const mavlink_message_t *msg, const struct sockaddr_in *from) {
    if (!sequence_ok(n, msg, from)) {
        n->rejected++;
        return 0;
    }
    if (msg->msgid == MAVLINK_MSG_ID_HEARTBEAT && mavlink_msg_heartbeat_get_type(msg) != MAV_TYPE_ROCKET)
        return 0; /* not a plant's: ignored */
    if (!admitted(n, msg, from)) {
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
        guidance_add(&n->guidance, g);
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
        on_announcement(n, d.x, d.y);
        break;
    }
    case MAVLINK_MSG_ID_HEARTBEAT: {
        uint32_t mode = mavlink_msg_heartbeat_get_custom_mode(msg);
        if (mode > RIG_MODE_STOPPED) {
            n->rejected++;
            break;
        }
        n->rx++;
        if (mode == RIG_MODE_STOPPED || mode == RIG_MODE_INIT || mode == RIG_MODE_WAITING) {
            if (mode == RIG_MODE_STOPPED && !n->keep_running && n->answered)
                return 1;
            new_run(n);
        }
        break;
    }
    case MAVLINK_MSG_ID_SYS_STATUS:
        n->rx++;
        break;
    default:
        break; /* valid traffic this autopilot does not use: ignored */
    }
    return 0;
}

static int on_datagram(node *n, const uint8_t *buf, ssize_t len, const struct sockaddr_in *from) {
    mavlink_message_t msg;
    mavlink_status_t status;
    int stop = 0;
    for (ssize_t i = 0; i < len; i++) {
        uint8_t got = mavlink_frame_char(PLANT_CHANNEL, buf[i], &msg, &status);
        if (got == MAVLINK_FRAMING_OK)
            stop |= on_message(n, &msg, from);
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

static int parse_udpout(const char *url, struct sockaddr_in *out) {
    char host[64];
    int port;
    if (sscanf(url, "udpout:%63[^:]:%d", host, &port) != 2 || port <= 0 || port > 65535)
        return -1;
    memset(out, 0, sizeof *out);
    out->sin_family = AF_INET;
    out->sin_port = htons((uint16_t)port);
    return inet_pton(AF_INET, strcmp(host, "localhost") == 0 ? "127.0.0.1" : host, &out->sin_addr) == 1 ? 0 : -1;
}

static const char USAGE[] =
    "usage: c-autopilot [--transport mavlink] [--mavlink udpout:HOST:PORT] [--controller pd|fuzzy] "
    "[--params FILE] [--set NAME=VALUE] [--gcs udpin:HOST:PORT] [--signing-key-file FILE | --no-signing] "
    "[--stale-after-s S] [--max-runtime-s S] [--keep-running] [--summary-json FILE] [--quiet]\n";

static int usage(const char *why) {
    fprintf(stderr, "c-autopilot: %s (--help for usage)\n", why);
    return 2;
}

static int positive(const char *text, double *out) {
    char *end;
    *out = strtod(text, &end);
    return *end == '\0' && isfinite(*out) && *out > 0.0;
}

int main(int argc, char **argv) {
    static node n;
    const char *url = "udpout:127.0.0.1:14560", *summary = NULL, *gcs_url = NULL, *key_file = NULL;
    int no_signing = 0;
    double max_runtime_s = 0.0;
    char why[320];
    params_defaults(&n.params);
    n.stale_after_s = RIG_STALE_AFTER_S;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(a, "--help") == 0) {
            fputs(USAGE, stdout);
            return 0;
        } else if (strcmp(a, "--quiet") == 0) n.quiet = 1;
        else if (strcmp(a, "--keep-running") == 0) n.keep_running = 1;
        else if (strcmp(a, "--no-signing") == 0) no_signing = 1;
        else if (v == NULL) {
            snprintf(why, sizeof why, "%s: unknown option or without its value", a);
            return usage(why);
        }
        else if (strcmp(a, "--transport") == 0) {
            if (strcmp(v, "mavlink") != 0) return usage("this build speaks MAVLink only (--transport mavlink)");
            i++;
        } else if (strcmp(a, "--mavlink") == 0) url = argv[++i];
        else if (strcmp(a, "--controller") == 0) {
            if (strcmp(v, "pd") != 0 && strcmp(v, "fuzzy") != 0) return usage("--controller: pd or fuzzy");
            n.ctl.kind_fuzzy = strcmp(v, "fuzzy") == 0;
            i++;
        } else if (strcmp(a, "--params") == 0) {
            if (params_load(&n.params, argv[++i], why, sizeof why) != 0) return usage(why);
        } else if (strcmp(a, "--set") == 0) {
            char name[64];
            double value;
            if (sscanf(v, "%63[^=]=%lf", name, &value) != 2) return usage("--set: expected NAME=VALUE");
            if (params_set(&n.params, name, value, 1000.0, why, sizeof why) != 0) return usage(why);
            i++;
        } else if (strcmp(a, "--gcs") == 0) gcs_url = argv[++i];
        else if (strcmp(a, "--signing-key-file") == 0) key_file = argv[++i];
        else if (strcmp(a, "--summary-json") == 0) summary = argv[++i];
        else if (strcmp(a, "--stale-after-s") == 0) {
            if (!positive(argv[++i], &n.stale_after_s)) return usage("--stale-after-s: a positive number");
        } else if (strcmp(a, "--max-runtime-s") == 0) {
            if (!positive(argv[++i], &max_runtime_s)) return usage("--max-runtime-s: a positive number");
        } else {
            snprintf(why, sizeof why, "unknown option %s", a);
            return usage(why);
        }
    }
    if (parse_udpout(url, &n.plant) != 0) return usage("--mavlink: expected udpout:IPV4:PORT");
    if (no_signing && key_file != NULL) return usage("--no-signing and --signing-key-file contradict each other");
    uint8_t key[32];
    int keyed = no_signing ? 0 : signing_key(key_file, key, why, sizeof why);
    if (keyed < 0) return usage(why);
    if (keyed) { /* the plant link only: a ground station's link stays unsigned, as MAVProxy's default */
        mavlink_status_t *rx[1] = {mavlink_get_channel_status(PLANT_CHANNEL)};
        signing_start(key, mavlink_get_channel_status(TX_CHANNEL), rx, 1);
    }
    if (controller_reset(&n, 1000.0) != 0) return usage(n.filter_problem);
    n.designed_rate_hz = 1000.0;
    n.fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (n.fd < 0) {
        perror("c-autopilot: socket");
        return 1;
    }
    if (gcs_url != NULL && gcs_open(&n.gcs, gcs_url, &n.params, why, sizeof why) != 0) return usage(why);
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    n.mode = RIG_MODE_WAITING;
    double start = monotonic_s();
    const char *outcome = "stopped";
    char outcome_text[64];
    say(&n, n.ctl.kind_fuzzy ? "fuzzy controller on mavlink, waiting for the plant" :
                           "pd controller on mavlink, waiting for the plant");
    for (;;) {
        double now = monotonic_s();
        if (stop_signal) {
            snprintf(outcome_text, sizeof outcome_text, "stopped by %s", stop_signal == SIGINT ? "SIGINT" : "SIGTERM");
            outcome = outcome_text;
            break;
        }
        if (max_runtime_s > 0.0 && now - start > max_runtime_s) {
            outcome = "max runtime reached";
            break;
        }
        if (n.mode != RIG_MODE_RUNNING)
            heartbeat(&n, now);
        gcs_heartbeat(&n.gcs, now, n.mode, n.mode == RIG_MODE_FAILSAFE ? MAV_STATE_CRITICAL : MAV_STATE_ACTIVE);
        if (n.mode == RIG_MODE_RUNNING && now - n.last_state_mono > n.stale_after_s) {
            n.mode = RIG_MODE_FAILSAFE;
            n.failsafe_engaged++;
            n.primed = 0;
            say(&n, "stale attitude: no state, FAILSAFE");
            n.next_heartbeat = 0.0;
        }
        fd_set ready;
        FD_ZERO(&ready);
        FD_SET(n.fd, &ready);
        int top = n.fd;
        if (n.gcs.fd > 0) {
            FD_SET(n.gcs.fd, &ready);
            top = n.gcs.fd > top ? n.gcs.fd : top;
        }
        struct timeval tv = {0, 50000};
        int got = select(top + 1, &ready, NULL, NULL, &tv);
        if (got < 0 && errno != EINTR) {
            perror("c-autopilot: select");
            break;
        }
        if (got <= 0)
            continue;
        if (n.gcs.fd > 0 && FD_ISSET(n.gcs.fd, &ready))
            n.params_changed |= gcs_receive(&n.gcs, n.designed_rate_hz);
        if (!FD_ISSET(n.fd, &ready))
            continue;
        uint8_t buf[2048];
        struct sockaddr_in from;
        socklen_t from_len = sizeof from;
        ssize_t len = recvfrom(n.fd, buf, sizeof buf, 0, (struct sockaddr *)&from, &from_len);
        if (len > 0 && on_datagram(&n, buf, len, &from)) {
            outcome = "plant stopped";
            break;
        }
    }
    n.mode = RIG_MODE_STOPPED;
    send_heartbeat(&n, RIG_MODE_STOPPED, RIG_HEALTH_OK);
    gcs_close(&n.gcs);
    if (summary != NULL) {
        FILE *fh = fopen(summary, "w");
        if (fh != NULL) {
            fprintf(fh, "{\"outcome\": \"%s\", \"controller\": \"%s\", \"answered\": %lu, \"clipped\": %lu, "
                        "\"non_finite\": %lu, \"unfiltered\": %lu, \"failsafe_engaged\": %lu, \"rejected\": %lu, "
                        "\"param_sets\": %lu, \"param_refused\": %lu}\n",
                    outcome, n.ctl.kind_fuzzy ? "fuzzy" : "pd", n.answered, n.clipped, n.non_finite, n.unfiltered,
                    n.failsafe_engaged, n.rejected, n.gcs.accepted, n.gcs.refused);
            fclose(fh);
        }
    }
    if (!n.quiet)
        fprintf(stderr, "c-autopilot: %s: answered %lu states, clipped %lu, failsafe %lux, rejected %lu\n", outcome,
                n.answered, n.clipped, n.failsafe_engaged, n.rejected);
    return 0;
}
