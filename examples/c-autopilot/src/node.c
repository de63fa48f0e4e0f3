/* The autopilot node (see node.h), as autopilot/node.py does it. */
#define _POSIX_C_SOURCE 200809L

#include "node.h"

#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

double monotonic_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int64_t monotonic_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

void node_say(const node *n, const char *text) {
    if (!n->quiet)
        fprintf(stderr, "c-autopilot: %s\n", text);
}

static void heartbeat(node *n, double now) {
    if (now < n->next_heartbeat)
        return;
    n->next_heartbeat = now + RIG_HEARTBEAT_PERIOD_S;
    n->wire.send_heartbeat(n, n->mode, n->mode == RIG_MODE_FAILSAFE ? RIG_HEALTH_DEGRADED : RIG_HEALTH_OK);
    n->wire.send_counters(n);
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

int node_start(node *n, char *why, size_t why_len) {
    n->mode = RIG_MODE_WAITING;
    if (controller_reset(n, 1000.0) != 0) {
        snprintf(why, why_len, "%s", n->filter_problem);
        return -1;
    }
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
    for (int ch = 0; ch < 3; ch++) {
        memcpy(c->filters[ch].sos, designed[ch].sos, sizeof designed[ch].sos);
        c->filters[ch].passes = designed[ch].passes;
    }
}

/* With a ground station: each change reported to the plant just before the first answer it acts on. */
static void report_changes(node *n, uint64_t seq) {
    char text[120];
    for (int i = 0; i < n->gcs.n_pending; i++) {
        snprintf(text, sizeof text, "%s %.9g -> %.9g from wire state %llu", n->params.names[n->gcs.pending_index[i]],
                 n->gcs.pending_old[i], n->gcs.pending_new[i], (unsigned long long)seq);
        node_say(n, text);
        if (n->wire.send_parameter != NULL)
            n->wire.send_parameter(n, n->gcs.pending_index[i], n->gcs.pending_new[i]);
    }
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

static void answer(node *n, uint64_t seq, uint64_t time_us, const double angles[3]) {
    if (n->filter_problem[0]) {
        n->unfiltered++;
        return;
    }
    const guidance *g = guidance_at(&n->guidance, time_us);
    double reference[3] = {g->pitch_rad, g->yaw_rad, g->roll_rad};
    if (n->params_changed) {
        controller_retune(n);
        n->params_changed = 0;
        report_changes(n, seq);
    }
    if (!n->primed) {
        /* A run starts at rest on a zero reference, so sample 0 keeps the paper's derivative
         * kick; joining later (or after a failsafe) starts bumplessly. */
        if (seq != 0)
            controller_prime(&n->ctl, reference, angles);
        n->primed = 1;
    }
    double dt = n->has_last && time_us > n->last_time_us ? (double)(time_us - n->last_time_us) * 1e-6
                                                         : 1.0 / n->rate_hz;
    int64_t t0 = monotonic_ns();
    double deltas[3];
    for (int ch = 0; ch < 3; ch++)
        deltas[ch] = controller_step(&n->ctl, ch, reference[ch], angles[ch], dt);
    int64_t compute_ns = monotonic_ns() - t0;
    n->has_last = 1;
    n->last_time_us = time_us;
    if (!isfinite(deltas[0]) || !isfinite(deltas[1]) || !isfinite(deltas[2])) {
        /* Clipping would turn a NaN into full deflection: send nothing, the plant's watchdog sees it. */
        if (n->non_finite++ == 0) {
            char text[160];
            snprintf(text, sizeof text, "controller output is not finite: state %llu left unanswered",
                     (unsigned long long)seq);
            node_say(n, text);
        }
        return;
    }
    double fs = n->full_scale_rad, clipped[3];
    int flags = 0;
    for (int ch = 0; ch < 3; ch++) {
        clipped[ch] = deltas[ch] > fs ? fs : (deltas[ch] < -fs ? -fs : deltas[ch]);
        if (clipped[ch] != deltas[ch])
            flags = RIG_COMMAND_CLIPPED;
    }
    n->clipped += flags != 0;
    n->wire.send_command(n, seq, time_us, clipped, flags, (uint32_t)(compute_ns / 1000));
    n->answered++;
}

void node_tick(node *n, double now) {
    if (n->mode != RIG_MODE_RUNNING)
        heartbeat(n, now);
    gcs_heartbeat(&n->gcs, now, n->mode, n->mode == RIG_MODE_FAILSAFE ? RIG_HEALTH_DEGRADED : RIG_HEALTH_OK);
    if (n->mode == RIG_MODE_RUNNING && now - n->last_state_mono > n->stale_after_s) {
        n->mode = RIG_MODE_FAILSAFE;
        n->failsafe_engaged++;
        n->primed = 0;
        node_say(n, "stale attitude: no state, FAILSAFE");
        n->next_heartbeat = 0.0;
    }
}

void node_on_state(node *n, uint64_t seq, uint64_t time_us, const double angles[3]) {
    if (!n->announced || guidance_at(&n->guidance, time_us) == NULL)
        return; /* cannot answer before the plant said what to track and how to scale */
    if (n->mode != RIG_MODE_RUNNING) {
        if (n->mode == RIG_MODE_FAILSAFE)
            node_say(n, "attitude back, RUNNING");
        n->mode = RIG_MODE_RUNNING;
        n->next_heartbeat = 0.0;
    }
    n->last_state_mono = monotonic_s();
    answer(n, seq, time_us, angles);
    heartbeat(n, n->last_state_mono); /* in the slack after the answer, never before it */
}

void node_on_guidance(node *n, guidance g) { guidance_add(&n->guidance, g); }

void node_on_announcement(node *n, double full_scale_rad, double rate_hz) {
    n->full_scale_rad = full_scale_rad, n->rate_hz = rate_hz, n->announced = 1;
    if (n->gcs.fd > 0 && !n->params_reported && n->wire.send_parameter != NULL) {
        for (int i = 0; i < n->params.n; i++)
            n->wire.send_parameter(n, i, n->params.values[i]);
        n->params_reported = 1;
    }
    int active = n->ctl.config.n_sections[0] || n->ctl.config.n_sections[1] || n->ctl.config.n_sections[2];
    if (!active || (rate_hz == n->designed_rate_hz && !n->filter_problem[0]))
        return;
    char text[320];
    if (controller_reset(n, rate_hz) != 0) {
        snprintf(text, sizeof text, "the plant runs at %g Hz, where the structural filters cannot be designed: %s; "
                 "no state is answered", rate_hz, n->filter_problem);
        node_say(n, text);
        return;
    }
    n->primed = 0;
    snprintf(text, sizeof text, "structural filters designed for the plant's %g Hz", rate_hz);
    node_say(n, text);
}

static void new_run(node *n) {
    if (!n->has_last)
        return;
    controller_reset(n, n->designed_rate_hz);
    n->has_last = 0;
    n->guidance.n = 0; /* the next run's plant sends its own */
    n->primed = 0;
    n->params_reported = 0;
    node_say(n, "the plant's run ended: controllers reset for the next run");
}

int node_on_plant_mode(node *n, int mode) {
    if (mode == RIG_MODE_STOPPED || mode == RIG_MODE_INIT || mode == RIG_MODE_WAITING) {
        if (mode == RIG_MODE_STOPPED && !n->keep_running && n->answered)
            return 1;
        new_run(n);
    }
    return 0;
}
