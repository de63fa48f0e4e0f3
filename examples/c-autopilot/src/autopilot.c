/* The rig's autopilot in C99, written from docs/wire-contract.md: the command line and the loop.
 *
 *   c-autopilot [--transport mavlink|can] [--mavlink udpout:HOST:PORT]
 *               [--can-interface socketcan] [--can-channel CHANNEL]
 *               [--controller pd|fuzzy] [--params FILE] [--set NAME=VALUE ...] [--gcs udpin:HOST:PORT]
 *               [--signing-key-file FILE | --no-signing]   (MAVLink: else signed when $HIL_MAVLINK_KEY is set)
 *               [--stale-after-s S] [--max-runtime-s S] [--keep-running] [--summary-json FILE] [--quiet]
 *
 * The node (node.c) heartbeats as an autopilot, answers every state once with the PD or the fuzzy
 * PD of the paper (after the structural filters its parameters give), reports FAILSAFE when
 * states stop for --stale-after-s, and exits on the plant's STOPPED (--keep-running: resets for
 * the next run); the wire (wire_mavlink.c, wire_can.c) carries it. With --gcs it answers the
 * MAVLink parameter protocol there (gcs.c). Exit 0 after a run, 2 on a usage error. */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>

#include "node.h"
#include "wire_can.h"
#include "wire_mavlink.h"

static volatile sig_atomic_t stop_signal = 0;
static void on_signal(int signum) { stop_signal = signum; }

static const char USAGE[] =
    "usage: c-autopilot [--transport mavlink|can] [--mavlink udpout:HOST:PORT] [--can-interface socketcan] "
    "[--can-channel CHANNEL] [--controller pd|fuzzy] [--params FILE] [--set NAME=VALUE] [--gcs udpin:HOST:PORT] "
    "[--signing-key-file FILE | --no-signing] [--stale-after-s S] [--max-runtime-s S] [--keep-running] "
    "[--summary-json FILE] [--quiet]\n";

static int usage(const char *why) {
    fprintf(stderr, "c-autopilot: %s (--help for usage)\n", why);
    return 2;
}

static int positive(const char *text, double *out) {
    char *end;
    *out = strtod(text, &end);
    return *end == '\0' && isfinite(*out) && *out > 0.0;
}

static void write_summary(const node *n, const char *path, const char *outcome) {
    FILE *fh = fopen(path, "w");
    if (fh == NULL)
        return;
    fprintf(fh, "{\"outcome\": \"%s\", \"controller\": \"%s\", \"transport\": \"%s\", \"answered\": %lu, "
                "\"clipped\": %lu, \"non_finite\": %lu, \"unfiltered\": %lu, \"failsafe_engaged\": %lu, "
                "\"rejected\": %lu, \"parameter_sets\": %lu, \"parameter_sets_refused\": %lu}\n",
            outcome, n->ctl.kind_fuzzy ? "fuzzy" : "pd", n->wire.name, n->answered, n->clipped, n->non_finite,
            n->unfiltered, n->failsafe_engaged, n->rejected, n->gcs.accepted, n->gcs.refused);
    fclose(fh);
}

int main(int argc, char **argv) {
    static node n;
    const char *transport = "mavlink", *url = "udpout:127.0.0.1:14560", *summary = NULL, *gcs_url = NULL,
               *key_file = NULL, *can_interface = "socketcan", *can_channel = "vcan0";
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
        } else if (strcmp(a, "--transport") == 0) {
            if (strcmp(v, "mavlink") != 0 && strcmp(v, "can") != 0) return usage("--transport: mavlink or can");
            transport = argv[++i];
        } else if (strcmp(a, "--mavlink") == 0) url = argv[++i];
        else if (strcmp(a, "--can-interface") == 0) can_interface = argv[++i];
        else if (strcmp(a, "--can-channel") == 0) can_channel = argv[++i];
        else if (strcmp(a, "--controller") == 0) {
            if (strcmp(v, "pd") != 0 && strcmp(v, "fuzzy") != 0) return usage("--controller: pd or fuzzy");
            n.ctl.kind_fuzzy = strcmp(v, "fuzzy") == 0;
            i++;
        } else if (strcmp(a, "--params") == 0) {
            if (params_load(&n.params, argv[++i], why, sizeof why) != 0) return usage(why);
        } else if (strcmp(a, "--set") == 0) {
            char name[64], rest[64], *end;
            if (sscanf(v, "%63[^=]=%63s", name, rest) != 2) return usage("--set: expected NAME=VALUE");
            double value = strtod(rest, &end);
            if (*end != '\0') {
                snprintf(why, sizeof why, "--set: %s: %s is not a number", name, rest);
                return usage(why);
            }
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
    if (no_signing && key_file != NULL) return usage("--no-signing and --signing-key-file contradict each other");
    if (node_start(&n, why, sizeof why) != 0) return usage(why);
    int opened = strcmp(transport, "can") == 0 ? wire_can_open(&n, can_interface, can_channel, why, sizeof why)
                                               : wire_mavlink_open(&n, url, no_signing, key_file, why, sizeof why);
    if (opened != 0) return usage(why);
    if (gcs_url != NULL && gcs_open(&n.gcs, gcs_url, &n.params, why, sizeof why) != 0) return usage(why);
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    double start = monotonic_s();
    const char *outcome = "stopped";
    char text[160];
    snprintf(text, sizeof text, "%s controller on %s%s, waiting for the plant", n.ctl.kind_fuzzy ? "fuzzy" : "pd",
             n.wire.name, n.wire.signed_link ? " (signed)" : "");
    node_say(&n, text);
    for (;;) {
        double now = monotonic_s();
        if (stop_signal) {
            snprintf(text, sizeof text, "stopped by %s", stop_signal == SIGINT ? "SIGINT" : "SIGTERM");
            outcome = text;
            break;
        }
        if (max_runtime_s > 0.0 && now - start > max_runtime_s) {
            outcome = "max runtime reached";
            break;
        }
        node_tick(&n, now);
        fd_set ready;
        FD_ZERO(&ready);
        FD_SET(n.wire.fd, &ready);
        int top = n.wire.fd;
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
            n.params_changed |= gcs_receive(&n.gcs, n.announced ? n.rate_hz : n.designed_rate_hz);
        if (FD_ISSET(n.wire.fd, &ready) && n.wire.receive(&n)) {
            outcome = "plant stopped";
            break;
        }
    }
    n.mode = RIG_MODE_STOPPED;
    n.wire.send_heartbeat(&n, RIG_MODE_STOPPED, RIG_HEALTH_OK);
    gcs_close(&n.gcs);
    if (summary != NULL)
        write_summary(&n, summary, outcome);
    if (!n.quiet)
        fprintf(stderr, "c-autopilot: %s: answered %lu states, clipped %lu, failsafe %lux, rejected %lu\n", outcome,
                n.answered, n.clipped, n.failsafe_engaged, n.rejected);
    return 0;
}
