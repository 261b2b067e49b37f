/* onboard_example.c: the robot's loop as an example of static/c/rada_link (docs/telemetry.md).
 *
 *   onboard_example --listen HOST:PORT --console HOST:PORT [--key-file FILE] [--duration S]
 *                   [--watchdog-deg D] [--watchdog-s S]
 *
 * Receives the console's packets on --listen (commands, controller update chunks, rollback
 * requests), runs the heartbeat rule and its controllers: the LQG exported by
 * `rada design --format cpp` as the built-in one (the header is C99 too), then any update the
 * console sends, checked, swapped in bumpless at a period boundary, rolled back on request or by
 * the watchdog (rada_onboard_*: a state-space controller or the PID set; D degrees within S
 * seconds of a swap, defaults RADA_WATCHDOG_DEG and RADA_WATCHDOG_S of rada_link.h, S = 0:
 * off). Sends telemetry to --console at 100 Hz, authenticated with the 32-byte key file of
 * `rada keygen` if --key-file (or --key) is given.
 * Runs until --duration seconds have passed (default: forever), then prints its link counters
 * as JSON on stdout ({"accepted": N, "dropped": {...}}, LinkStats.to_json's format) and the
 * count of its swaps on stderr.
 *
 * THE PLANT IS A STAND-IN: there are no sensors or motors here. The measured xdot, ydot and psi
 * follow the references in force with a first-order lag (time constant PLANT_TAU_S, integrated
 * over the time actually elapsed between periods), x and y integrate the velocities, phi and
 * theta stay 0, the batteries read 12 V. The controller runs
 * on [refs; measurements] and its commands U are reported in the telemetry, but nothing applies
 * them (the motor commands the mixing gives are reported). Telemetry carries the SIMULATED flag.
 * On a robot, replace read_sensors() and write_motors().
 *
 * The library is C99 + libc; this example also uses POSIX (sockets, poll, clock_gettime).
 * Build:
 *   rada design --controller lqg --format cpp > lqg.h
 *   cc -std=c99 -O2 -I. -Istatic/c -o onboard static/c/onboard_example.c static/c/rada_link.c -lm
 */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>

#include "rada_link.h"

#ifndef RADA_CONTROLLER_HEADER
#define RADA_CONTROLLER_HEADER "lqg.h"
#endif
#include RADA_CONTROLLER_HEADER

/* The built-in controller is the full LQG of eq. 6.21: v = [5 references; 5 outputs], U has
 * 5, its 13 states the 8 estimates of eq. 6.1 then the 5 integrators (controllers/lqg.py). */
typedef char onboard_needs_the_lqg_layout[(rada_lqg_n_inputs == 10 && rada_lqg_n_outputs == 5 &&
                                           rada_lqg_n_states == 13) ? 1 : -1];

#define PERIOD_S (1.0 / RADA_TELEMETRY_RATE_HZ)
#define PLANT_TAU_S 0.2
#define VELOCITY_LIMIT 0.5 /* |xdot_ref|, |ydot_ref| clamped to this [m/s] (REFS_CLAMPED) */
#define CONTROLLER_CODE 2 /* lqg, controllers.registry */
/* The built-in LQG's mixing (eq. 3.37): the design model's nominal propeller command and sign
 * offset (Table 4.5's, `rada params`: u_nom, u_sign_offset); the header carries the matrices. */
#define BUILTIN_U_NOM 14494.27098848499
#define BUILTIN_SIGN_OFFSET 6656.0
#define QUEUE_MAX 64 /* update chunks and rollback requests between two periods at most */

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int sig) {
    (void)sig;
    stop_requested = 1;
}

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* "HOST:PORT" (IPv6 as "[::1]:PORT") into an address; 0 on success. */
static int resolve(const char *text, int passive, struct sockaddr_storage *addr,
                   socklen_t *len, int *family) {
    char host[256];
    const char *colon = strrchr(text, ':'), *h = text;
    size_t n;
    struct addrinfo hints, *res = NULL;
    if (colon == NULL || colon == text) return -1;
    n = (size_t)(colon - text);
    if (text[0] == '[' && n >= 2 && text[n - 1] == ']') { /* [v6]:port */
        h = text + 1;
        n -= 2;
    }
    if (n >= sizeof host) return -1;
    memcpy(host, h, n);
    host[n] = '\0';
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_DGRAM;
    hints.ai_flags = passive ? AI_PASSIVE : 0;
    if (getaddrinfo(host, colon + 1, &hints, &res) != 0 || res == NULL) return -1;
    memcpy(addr, res->ai_addr, res->ai_addrlen);
    *len = (socklen_t)res->ai_addrlen;
    *family = res->ai_family;
    freeaddrinfo(res);
    return 0;
}

/* The 32 raw bytes of a key file; 0 on success. Warns about group/other permissions. */
static int read_key(const char *path, uint8_t key[RADA_KEY_SIZE]) {
    uint8_t extra;
    struct stat st;
    FILE *f = fopen(path, "rb");
    size_t n;
    if (f == NULL) {
        fprintf(stderr, "key file %s: %s\n", path, strerror(errno));
        return -1;
    }
    n = fread(key, 1, RADA_KEY_SIZE, f);
    if (n != RADA_KEY_SIZE || fread(&extra, 1, 1, f) != 0) {
        fprintf(stderr, "key file %s: a key is exactly %d bytes\n", path, RADA_KEY_SIZE);
        fclose(f);
        return -1;
    }
    if (fstat(fileno(f), &st) == 0 && (st.st_mode & 077))
        fprintf(stderr, "warning: key file %s is accessible by its group or others: "
                        "chmod 600 %s\n", path, path);
    fclose(f);
    return 0;
}

/* The plant stand-in (see the top of this file). */
typedef struct {
    double y[5];         /* phi, theta, psi, xdot, ydot */
    double positions[2]; /* x, y */
} plant;

static void read_sensors(const plant *p, double y[5], double positions[2]) {
    memcpy(y, p->y, sizeof p->y);
    memcpy(positions, p->positions, sizeof p->positions);
}

static void write_motors(plant *p, const double motors[8], const double refs[5], double dt) {
    const double a = dt < PLANT_TAU_S ? dt / PLANT_TAU_S : 1.0;
    (void)motors; /* a real robot writes its eight motor commands here */
    p->y[2] += a * (refs[2] - p->y[2]);
    p->y[3] += a * (refs[3] - p->y[3]);
    p->y[4] += a * (refs[4] - p->y[4]);
    p->positions[0] += dt * p->y[3];
    p->positions[1] += dt * p->y[4];
}

/* Clamp *v to [-limit, limit]; 1 if it changed. */
static int clamp(double *v, double limit) {
    if (*v > limit) {
        *v = limit;
        return 1;
    }
    if (*v < -limit) {
        *v = -limit;
        return 1;
    }
    return 0;
}

static void print_stats(const rada_link *link) {
    int i;
    printf("{\"accepted\": %lu, \"dropped\": {", (unsigned long)link->accepted);
    for (i = 1; i <= RADA_DROP_COUNT; ++i)
        printf("%s\"%s\": %lu", i > 1 ? ", " : "", rada_drop_name(-i),
               (unsigned long)rada_link_dropped(link, -i));
    printf("}}\n");
}

static int usage(void) {
    fprintf(stderr, "usage: onboard_example --listen HOST:PORT --console HOST:PORT "
                    "[--key-file FILE] [--duration S] [--watchdog-deg D] [--watchdog-s S]\n");
    return 2;
}

/* The built-in controller: the header's LQG. */
static void builtin_controller(rada_controller *c) {
    int i, j;
    memset(c, 0, sizeof *c);
    c->kind = RADA_KIND_STATE_SPACE;
    c->code = CONTROLLER_CODE;
    c->mixing = RADA_MIXING_YAW;
    c->n = rada_lqg_n_states;
    c->Ts = rada_lqg_Ts;
    c->u_nom = BUILTIN_U_NOM;
    c->sign_offset = BUILTIN_SIGN_OFFSET;
    for (i = 0; i < c->n; ++i)
        c->roles[i] = (uint8_t)(i < 8 ? i : RADA_ROLE_INTEGRATOR + (i - 8));
    for (i = 0; i < c->n; ++i) {
        for (j = 0; j < c->n; ++j) c->A[i * c->n + j] = rada_lqg_A[i][j];
        for (j = 0; j < 10; ++j) c->B[i * 10 + j] = rada_lqg_B[i][j];
    }
    for (i = 0; i < 5; ++i) {
        for (j = 0; j < c->n; ++j) c->C[i * c->n + j] = rada_lqg_C[i][j];
        for (j = 0; j < 10; ++j) c->D[i * 10 + j] = rada_lqg_D[i][j];
    }
}

int main(int argc, char **argv) {
    const char *listen_at = NULL, *console_at = NULL, *key_path = NULL;
    double duration = -1.0, t0, next_tick, last_tick, received_at = 0.0, held_psi = 0.0;
    double watchdog_deg = RADA_WATCHDOG_DEG, watchdog_s = RADA_WATCHDOG_S;
    struct sockaddr_storage laddr, caddr;
    socklen_t llen, clen;
    int lfam, cfam, sock, out, i, have_cmd = 0;
    uint8_t key[RADA_KEY_SIZE];
    static uint8_t buf[4096];
    static rada_link link;
    static rada_packet pkt, queue[QUEUE_MAX];
    static rada_onboard onboard;
    static rada_controller builtin;
    size_t nq = 0;
    unsigned long queue_overflows = 0;
    rada_command last;
    plant p;
    double U[5], motors[8];

    for (i = 1; i < argc; ++i) {
        if (i + 1 < argc && strcmp(argv[i], "--listen") == 0) listen_at = argv[++i];
        else if (i + 1 < argc && strcmp(argv[i], "--console") == 0) console_at = argv[++i];
        else if (i + 1 < argc && (strcmp(argv[i], "--key-file") == 0 ||
                                  strcmp(argv[i], "--key") == 0))
            key_path = argv[++i];
        else if (i + 1 < argc && strcmp(argv[i], "--duration") == 0)
            duration = strtod(argv[++i], NULL);
        else if (i + 1 < argc && strcmp(argv[i], "--watchdog-deg") == 0)
            watchdog_deg = strtod(argv[++i], NULL);
        else if (i + 1 < argc && strcmp(argv[i], "--watchdog-s") == 0)
            watchdog_s = strtod(argv[++i], NULL);
        else return usage();
    }
    if (!(watchdog_deg > 0.0 && watchdog_deg <= 90.0) || !(watchdog_s >= 0.0 && watchdog_s < 1e9)) {
        fprintf(stderr, "--watchdog-deg must be in (0, 90] and --watchdog-s >= 0\n");
        return 2;
    }
    builtin_controller(&builtin);
    rada_onboard_init(&onboard, &builtin, watchdog_deg, watchdog_s);
    if (listen_at == NULL || console_at == NULL) return usage();
    if (resolve(listen_at, 1, &laddr, &llen, &lfam) != 0) {
        fprintf(stderr, "bad --listen address %s\n", listen_at);
        return 2;
    }
    if (resolve(console_at, 0, &caddr, &clen, &cfam) != 0) {
        fprintf(stderr, "bad --console address %s\n", console_at);
        return 2;
    }
    if (key_path != NULL && read_key(key_path, key) != 0) return 2;
    rada_link_init(&link, key_path != NULL ? key : NULL, key_path != NULL ? RADA_KEY_SIZE : 0,
                   now_s());
    memset(key, 0, sizeof key);

    sock = socket(lfam, SOCK_DGRAM, 0);
    out = socket(cfam, SOCK_DGRAM, 0);
    if (sock < 0 || out < 0 || bind(sock, (struct sockaddr *)&laddr, llen) != 0) {
        fprintf(stderr, "cannot open the sockets: %s\n", strerror(errno));
        return 1;
    }
    fcntl(sock, F_SETFL, fcntl(sock, F_GETFL) | O_NONBLOCK);
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);

    memset(&p, 0, sizeof p);
    memset(&last, 0, sizeof last);
    t0 = now_s();
    next_tick = last_tick = t0;
    while (!stop_requested && (duration < 0.0 || now_s() - t0 < duration)) {
        struct pollfd pfd;
        double now = now_s(), refs3[3], refs[5];
        int wait_ms = (int)((next_tick - now) * 1000.0), lost, clamped;
        rada_telemetry t;
        size_t n;
        pfd.fd = sock;
        pfd.events = POLLIN;
        pfd.revents = 0;
        if (wait_ms > 0) poll(&pfd, 1, wait_ms);
        for (;;) { /* every datagram waiting */
            ssize_t got = recv(sock, buf, sizeof buf, 0);
            double at;
            if (got < 0) break;
            at = now_s();
            if (rada_packet_decode(&link, buf, (size_t)got, at, &pkt) != RADA_ACCEPTED) continue;
            if (pkt.type == RADA_TYPE_COMMAND) {
                last = pkt.command;
                have_cmd = 1;
                received_at = at;
            } else if (nq < QUEUE_MAX) { /* taken at the next period's start */
                queue[nq++] = pkt;
            } else {
                queue_overflows += 1; /* the console resends what is not acknowledged */
            }
        }
        now = now_s();
        if (now < next_tick) continue;
        next_tick += PERIOD_S;
        if (next_tick < now) next_tick = now + PERIOD_S; /* fell behind: do not burst */

        /* the heartbeat rule; heading held while lost; the robot's clamps (docs/telemetry.md) */
        lost = rada_commanded_refs(have_cmd ? &last : NULL, received_at, now,
                                   RADA_HEARTBEAT_TIMEOUT_S, RADA_HOLD_S, refs3);
        clamped = 0;
        if (lost) {
            refs3[0] = held_psi;
        } else {
            clamped = clamp(&refs3[0], RADA_YAW_REF_LIMIT) | clamp(&refs3[1], VELOCITY_LIMIT) |
                      clamp(&refs3[2], VELOCITY_LIMIT);
            held_psi = refs3[0];
        }
        refs[0] = 0.0; /* phi_ref */
        refs[1] = 0.0; /* theta_ref */
        refs[2] = refs3[0];
        refs[3] = refs3[1];
        refs[4] = refs3[2];

        memset(&t, 0, sizeof t);
        read_sensors(&p, t.y, t.positions);
        /* updates and rollbacks at this boundary, the watchdog, then the controller in force */
        rada_onboard_period(&onboard, queue, nq, now, 0, refs, t.y, U, motors);
        nq = 0;
        write_motors(&p, motors, refs, now - last_tick);
        last_tick = now;

        for (i = 0; i < 5; ++i) {
            t.U[i] = U[i];
            t.refs[i] = refs[i];
        }
        for (i = 0; i < 8; ++i) t.motors[i] = (float)motors[i];
        t.batteries[0] = 12.0f;
        t.batteries[1] = 12.0f;
        rada_onboard_fields(&onboard, &t); /* controller, its id and since when, update_* */
        t.flags = (uint16_t)(RADA_FLAG_SIMULATED | (lost ? RADA_FLAG_HEARTBEAT_LOST : 0u) |
                             (clamped ? RADA_FLAG_REFS_CLAMPED : 0u) |
                             (have_cmd ? RADA_FLAG_COMMANDED : 0u));
        t.last_command_seq = have_cmd ? last.seq : 0u;
        t.timestamp = now;
        n = rada_telemetry_encode(&link, &t, now, buf, sizeof buf);
        if (n > 0) sendto(out, buf, n, 0, (struct sockaddr *)&caddr, clen);
    }
    print_stats(&link);
    fprintf(stderr, "onboard_example: %lu controller swaps, %lu update packets dropped "
                    "(queue full)\n", (unsigned long)onboard.swaps, queue_overflows);
    close(sock);
    close(out);
    return 0;
}
