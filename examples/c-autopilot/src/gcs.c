/* The MAVLink parameter protocol as QGroundControl and MAVProxy use it: PARAM_REQUEST_LIST is
 * answered with every PARAM_VALUE (param_count, param_index), PARAM_REQUEST_READ by index or by
 * name, every PARAM_SET of a known name echoed (with the old value when refused). A PARAM_SET for
 * a name this autopilot does not have gets no answer, as the protocol has no way to say so; it
 * is counted. Values travel as float32 (MAV_PARAM_TYPE_REAL32). */
#define _POSIX_C_SOURCE 200809L

#include "gcs.h"

#include <arpa/inet.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include "common/mavlink.h"

#define GCS_CHANNEL MAVLINK_COMM_2
#define GCS_TX_CHANNEL MAVLINK_COMM_3

int gcs_open(gcs_link *g, const char *url, param_set *params, char *why, size_t why_len) {
    char host[64];
    int port;
    memset(g, 0, sizeof *g);
    g->params = params;
    if (sscanf(url, "udpin:%63[^:]:%d", host, &port) != 2 || port <= 0 || port > 65535) {
        snprintf(why, why_len, "--gcs: expected udpin:IPV4:PORT, got %s", url);
        return -1;
    }
    struct sockaddr_in at = {0};
    at.sin_family = AF_INET;
    at.sin_port = htons((uint16_t)port);
    if (inet_pton(AF_INET, host, &at.sin_addr) != 1) {
        snprintf(why, why_len, "--gcs: %s is not an IPv4 address", host);
        return -1;
    }
    g->fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (g->fd < 0 || bind(g->fd, (struct sockaddr *)&at, sizeof at) != 0) {
        snprintf(why, why_len, "--gcs: cannot listen on %s:%d (in use?)", host, port);
        if (g->fd >= 0)
            close(g->fd);
        g->fd = 0;
        return -1;
    }
    return 0;
}

static void send_to_gcs(gcs_link *g, mavlink_message_t *msg) {
    if (!g->has_peer)
        return;
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t len = mavlink_msg_to_send_buffer(buf, msg);
    (void)sendto(g->fd, buf, len, 0, (struct sockaddr *)&g->peer, sizeof g->peer);
}

static void param_value(gcs_link *g, int index, double value) {
    mavlink_message_t msg;
    char id[16];
    memset(id, 0, sizeof id);
    memcpy(id, g->params->names[index], strnlen(g->params->names[index], sizeof id));
    mavlink_msg_param_value_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, GCS_TX_CHANNEL, &msg, id,
                                      (float)value, MAV_PARAM_TYPE_REAL32, (uint16_t)g->params->n, (uint16_t)index);
    send_to_gcs(g, &msg);
}

void gcs_heartbeat(gcs_link *g, double now_s, int mode, int health) {
    static const uint8_t status_of_mode[] = {MAV_STATE_BOOT, MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL,
                                             MAV_STATE_POWEROFF};
    if (g->fd <= 0 || now_s < g->next_heartbeat_s)
        return;
    g->next_heartbeat_s = now_s + RIG_HEARTBEAT_PERIOD_S;
    mavlink_message_t msg;
    mavlink_msg_heartbeat_pack_chan(RIG_AUTOPILOT_SYSTEM_ID, RIG_COMPONENT_ID, GCS_TX_CHANNEL, &msg,
                                    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_GENERIC,
                                    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_HIL_ENABLED, (uint32_t)mode,
                                    health == RIG_HEALTH_DEGRADED ? MAV_STATE_CRITICAL : status_of_mode[mode]);
    send_to_gcs(g, &msg);
}

static int for_us(uint8_t system, uint8_t component) {
    return (system == 0 || system == RIG_AUTOPILOT_SYSTEM_ID) && (component == 0 || component == RIG_COMPONENT_ID);
}

static int on_message(gcs_link *g, const mavlink_message_t *msg, double rate_hz) {
    param_set *p = g->params;
    char name[17];
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_PARAM_REQUEST_LIST: {
        mavlink_param_request_list_t r;
        mavlink_msg_param_request_list_decode(msg, &r);
        if (for_us(r.target_system, r.target_component))
            for (int i = 0; i < p->n; i++)
                param_value(g, i, p->values[i]);
        return 0;
    }
    case MAVLINK_MSG_ID_PARAM_REQUEST_READ: {
        mavlink_param_request_read_t r;
        mavlink_msg_param_request_read_decode(msg, &r);
        if (!for_us(r.target_system, r.target_component))
            return 0;
        memcpy(name, r.param_id, 16);
        name[16] = '\0';
        int i = r.param_index >= 0 ? (r.param_index < p->n ? r.param_index : -1) : params_index(p, name);
        if (i < 0)
            g->refused++;
        else
            param_value(g, i, p->values[i]);
        return 0;
    }
    case MAVLINK_MSG_ID_PARAM_SET: {
        mavlink_param_set_t s;
        mavlink_msg_param_set_decode(msg, &s);
        if (!for_us(s.target_system, s.target_component))
            return 0;
        memcpy(name, s.param_id, 16);
        name[16] = '\0';
        int i = params_index(p, name);
        if (i < 0) {
            g->refused++;
            fprintf(stderr, "c-autopilot: PARAM_SET %s refused: no such parameter\n", name);
            return 0;
        }
        double old = p->values[i];
        char why[240];
        if (g->n_pending == GCS_MAX_PENDING) { /* checked before the value is taken: a refusal changes nothing */
            snprintf(why, sizeof why, "%s: %d changes already wait for the next state", name, GCS_MAX_PENDING);
        } else if (params_set(p, name, (double)s.param_value, rate_hz, why, sizeof why) == 0) {
            g->accepted++;
            g->pending_index[g->n_pending] = i;
            g->pending_old[g->n_pending] = old;
            g->pending_new[g->n_pending++] = p->values[i];
            param_value(g, i, p->values[i]);
            return 1;
        }
        g->refused++;
        fprintf(stderr, "c-autopilot: PARAM_SET refused: %s\n", why);
        param_value(g, i, old);
        return 0;
    }
    default:
        return 0;
    }
}

int gcs_receive(gcs_link *g, double rate_hz) {
    static uint8_t buf[65536];
    struct sockaddr_in from;
    socklen_t from_len = sizeof from;
    ssize_t len = recvfrom(g->fd, buf, sizeof buf, 0, (struct sockaddr *)&from, &from_len);
    if (len <= 0)
        return 0;
    g->peer = from; /* as pymavlink's udpin: answer whoever spoke last */
    g->has_peer = 1;
    int changed = 0;
    mavlink_message_t msg;
    mavlink_status_t status;
    for (ssize_t i = 0; i < len; i++)
        if (mavlink_frame_char(GCS_CHANNEL, buf[i], &msg, &status) == MAVLINK_FRAMING_OK)
            changed |= on_message(g, &msg, rate_hz);
    mavlink_get_channel_status(GCS_CHANNEL)->parse_state = MAVLINK_PARSE_STATE_IDLE;
    return changed;
}

void gcs_close(gcs_link *g) {
    if (g->fd > 0)
        close(g->fd);
    g->fd = 0;
}
