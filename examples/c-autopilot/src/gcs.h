/* The MAVLink parameter protocol on a ground-station link of the autopilot's own (--gcs). */
#ifndef GCS_H
#define GCS_H

#include <netinet/in.h>
#include <stdint.h>

#include "params.h"

#define GCS_MAX_PENDING 1024 /* changes accepted between two states (each reported to the plant) */

typedef struct {
    int fd; /* 0: no ground station link */
    struct sockaddr_in peer;
    int has_peer;
    param_set *params;
    double next_heartbeat_s;
    /* Changes accepted, acting from the next state: parameter index, old and new value. */
    int n_pending;
    int pending_index[GCS_MAX_PENDING];
    double pending_old[GCS_MAX_PENDING], pending_new[GCS_MAX_PENDING];
    unsigned long accepted, refused;
} gcs_link;

int gcs_open(gcs_link *g, const char *url, param_set *params, char *why, size_t why_len);
/* Everything waiting on the link; 1 if a PARAM_SET was accepted (it acts from the next state). */
int gcs_receive(gcs_link *g, double rate_hz);
void gcs_heartbeat(gcs_link *g, double now_s, int mode, int health);
void gcs_close(gcs_link *g);

#endif
