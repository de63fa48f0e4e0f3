/* The autopilot node, whatever the wire (docs/wire-contract.md, "Writing an autopilot"): modes and
 * heartbeats, the watchdog and its failsafe, the guidance that applies, one answer per state, run
 * boundaries, parameter changes at period boundaries. The wire (wire_mavlink.c, wire_can.c)
 * decodes what arrives into the node_on_* calls and sends what the node hands it. */
#ifndef NODE_H
#define NODE_H

#include <stdint.h>

#include "control.h"
#include "gcs.h"
#include "params.h"

typedef struct node node;

typedef struct {
    const char *name; /* "mavlink", "can" */
    void (*send_heartbeat)(node *n, int mode, int health);
    void (*send_counters)(node *n);
    /* The answer to the state of seq / time_us: deltas clipped to the full scale, flags
     * RIG_COMMAND_CLIPPED where they were, the computation's time. */
    void (*send_command)(node *n, uint64_t seq, uint64_t time_us, const double deltas_rad[3], int flags,
                         uint32_t compute_us);
    void (*send_parameter)(node *n, int index, double value); /* NULL: the wire has no frame for it */
    int (*receive)(node *n); /* what is waiting on fd, into node_on_*; 1: the run is over, exit */
    int fd;
    int signed_link; /* MAVLink 2 signing on */
    void *state; /* the wire's own */
} wire;

typedef struct {
    int kind_fuzzy;
    controller_config config;
    channel_filter filters[3];
    pd_state pd[3];
    double fuzzy_previous_error[3];
} controller;

struct node {
    wire wire;
    int announced;
    double full_scale_rad, rate_hz, designed_rate_hz;
    guidance_schedule guidance;
    param_set params;
    int params_changed;  /* a PARAM_SET accepted: the new numbers act from the next state */
    int params_reported; /* this run's plant has been sent the parameter list */
    controller ctl;
    int mode, primed, has_last;
    uint64_t last_time_us;
    char filter_problem[200];
    double last_state_mono, next_heartbeat;
    unsigned long tx, rx, rejected; /* the wire's counts: sent, accepted, refused */
    unsigned long answered, clipped, non_finite, unfiltered, failsafe_engaged;
    int quiet, keep_running;
    double stale_after_s;
    gcs_link gcs;
};

double monotonic_s(void);
void node_say(const node *n, const char *text);
int node_start(node *n, char *why, size_t why_len); /* controllers from the parameters, WAITING */
void node_tick(node *n, double now_s);              /* heartbeat when due (not running), watchdog */
void node_on_state(node *n, uint64_t seq, uint64_t time_us, const double angles_rad[3]); /* pitch, yaw, roll */
void node_on_guidance(node *n, guidance g);
void node_on_announcement(node *n, double full_scale_rad, double rate_hz);
int node_on_plant_mode(node *n, int mode); /* 1: the run is over and this process should exit */

#endif
