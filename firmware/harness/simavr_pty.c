/*
 * simavr_pty: run an Arduino Uno sketch (ATmega328P, 16 MHz) under simavr and
 * bridge its UART0 to a pseudo-terminal, so that host software talks to it
 * exactly as to a USB-connected board.
 *
 *   simavr_pty [--link PATH] [--speed X] [--boot-ms N] firmware.elf
 *
 * Why a harness of our own: simavr 1.6's bundled uart_pty stops delivering
 * input for good after ~511 bytes, and the simavr command cannot feed UART
 * input at all.
 *
 * What it emulates besides the UART:
 *  - DTR auto-reset: a real Uno resets when the host opens the port.  The
 *    harness watches the slave device with inotify (open and close events
 *    are queued, so even a close followed by an open within microseconds is
 *    seen, which polling for POLLHUP would miss); on the first open the AVR
 *    is reset and held "in the bootloader" until the host's open-time input
 *    flush (TIOCPKT_FLUSHREAD, the master runs in packet mode) or --boot-ms,
 *    so the banner printed by setup() reaches the host instead of being
 *    flushed away by pyserial's open().  --no-dtr emulates a board whose
 *    auto-reset is disabled (or an adapter without DTR).
 *  - A USB replug on SIGUSR1: the pty is replaced by a new one (the --link
 *    symlink is moved to it), the host's open descriptor sees a hang-up.
 *  - The stepper drivers: step/dir/enable pins of the CNC Shield V3 (X: step
 *    D2, dir D5; Y: step D3, dir D6; enable D8, active low) are watched and
 *    every finished motion is reported on stdout (see print_motion()).
 *  - The lamp output: the shield's CoolEn pin (A3 = PC3), reported on change.
 *
 * stdout (line buffered), one event per line:
 *   PTY <slave path>                      ready, host may open the port
 *   RESET sim_us=<t>                      DTR reset on open
 *   REPLUG <slave path>                   after SIGUSR1
 *   MOTION t0_us=.. t1_us=.. ...          a motion ended (no step for 50 ms)
 *   LAMP on=<0|1> sim_us=<t>              the lamp output changed
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <stdarg.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <sys/ioctl.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_extint.h>
#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>

#define MCU "atmega328p"
#define F_CPU_HZ 16000000UL
#define CHUNK_CYCLES 16000UL           /* 1 ms of simulated time between pty services */
#define MOTION_QUIET_CYCLES (F_CPU_HZ / 20) /* 50 ms without a step ends a motion */
#define STEP_PULSE_MIN_CYCLES 31       /* DRV8825: STEP high >= 1.9 us */
#define DIR_SETUP_MIN_CYCLES 11        /* DRV8825: DIR stable >= 650 ns before STEP */
#define RX_BACKLOG 4096

/* ---- simulated stepper drivers ---------------------------------------- */

typedef struct {
	const char *name;
	int dir_level;            /* DIR pin level: high = positive steps */
	int step_level;
	uint64_t dir_changed_at;  /* cycle of the last DIR edge */
	uint64_t step_rose_at;    /* cycle of the last STEP rising edge */
	long position;            /* net steps since the harness started (the motor) */
	long pulses;              /* rising edges in the current motion */
	uint64_t first_edge, second_edge;
	uint64_t min_interval;
} axis_t;

static avr_t *avr;
static axis_t axes[2] = { { .name = "pan" }, { .name = "tilt" } };
static int drivers_enabled;      /* EN (D8) low */
static long violations;          /* timing or enable faults a real driver would miss */
static uint64_t cycle_offset;    /* keeps simulated time monotonic across resets */
static uint64_t motion_start, last_step_at;
static int motion_active;

static uint64_t sim_cycles(void) { return cycle_offset + avr->cycle; }
static uint64_t cycles_to_us(uint64_t c) { return c / (F_CPU_HZ / 1000000UL); }

static void on_step(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	axis_t *a = param;
	uint64_t now = sim_cycles();
	int rising = value && !a->step_level;
	int falling = !value && a->step_level;
	a->step_level = value ? 1 : 0;
	if (falling && now - a->step_rose_at < STEP_PULSE_MIN_CYCLES)
		violations++;
	if (!rising)
		return;
	if (!drivers_enabled || now - a->dir_changed_at < DIR_SETUP_MIN_CYCLES)
		violations++;
	a->position += a->dir_level ? 1 : -1;
	if (a->pulses == 0)
		a->first_edge = now;
	else if (a->pulses == 1)
		a->second_edge = now;
	if (a->pulses > 0 && (a->min_interval == 0 || now - a->step_rose_at < a->min_interval))
		a->min_interval = now - a->step_rose_at;
	a->pulses++;
	a->step_rose_at = now;
	if (!motion_active) {
		motion_active = 1;
		motion_start = now;
	}
	last_step_at = now;
}

static void on_dir(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	axis_t *a = param;
	int level = value ? 1 : 0;
	if (level != a->dir_level)
		a->dir_changed_at = sim_cycles();
	a->dir_level = level;
}

static void on_enable(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	drivers_enabled = value ? 0 : 1;   /* active low */
}

static int lamp = -1;   /* the lamp output: unknown until the pin is first written */

static void set_lamp(int on)
{
	if (on == lamp)
		return;
	lamp = on;
	printf("LAMP on=%d sim_us=%llu\n", lamp, (unsigned long long)cycles_to_us(sim_cycles()));
}

static void on_lamp(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	set_lamp(value != 0);
}

static uint64_t first_interval_us(const axis_t *a)
{
	return a->pulses > 1 ? cycles_to_us(a->second_edge - a->first_edge) : 0;
}

/* One line per finished motion: where the motors are, how many pulses each
 * got, the first step interval (long when starting from rest under an
 * acceleration limit) and the shortest one (the top speed reached). */
static void print_motion(void)
{
	printf("MOTION t0_us=%llu t1_us=%llu", (unsigned long long)cycles_to_us(motion_start),
	       (unsigned long long)cycles_to_us(last_step_at));
	for (int i = 0; i < 2; i++) {
		axis_t *a = &axes[i];
		printf(" %s_pos=%ld %s_pulses=%ld %s_first_us=%llu %s_min_us=%llu",
		       a->name, a->position, a->name, a->pulses,
		       a->name, (unsigned long long)first_interval_us(a),
		       a->name, (unsigned long long)cycles_to_us(a->min_interval));
		a->pulses = 0;
		a->min_interval = 0;
	}
	printf(" enabled=%d violations=%ld\n", drivers_enabled, violations);
	motion_active = 0;
}

/* INT0 and INT1 share PD2/PD3 with the step pins.  simavr 1.6 polls a
 * low-level external interrupt every cycle while the pin is low, even with
 * the interrupt disabled, which keeps the simulated CPU from sleeping: the
 * sketch uses neither, so turn that polling off. */
static void stop_extint_polling(void)
{
	avr_extint_set_strict_lvl_trig(avr, 0, 0);
	avr_extint_set_strict_lvl_trig(avr, 1, 0);
}

static void watch_pin(char port, int pin, avr_irq_notify_t fn, void *param)
{
	avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), pin);
	avr_irq_register_notify(irq, fn, param);
}

/* ---- UART <-> pty bridge ------------------------------------------------ */

static int master_fd = -1;
static int inotify_fd = -1;
static int watch_id = -1;
static char slave_path[256];
static const char *link_path;
static int host_opens;           /* open descriptions of the slave (host side) */
static int dtr_reset = 1;        /* reset the AVR when the port is opened */
static int booting;              /* held in reset after a DTR pulse */
static struct timespec boot_deadline;
static long boot_ms = 250;

static uint8_t rx_buf[RX_BACKLOG]; /* host -> AVR bytes not yet taken by the UART */
static size_t rx_head, rx_len;
static uint8_t tx_buf[4096];       /* AVR -> host bytes of the current chunk */
static size_t tx_len;
static int uart_xoff;
static avr_irq_t *uart_input;

static void on_uart_output(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	if (tx_len < sizeof tx_buf)
		tx_buf[tx_len++] = (uint8_t)value;
}

static void on_uart_xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value; (void)param;
	uart_xoff = 0;
}

static void on_uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value; (void)param;
	uart_xoff = 1;
}

static void feed_uart(void)
{
	while (rx_len > 0 && !uart_xoff) {
		uint8_t byte = rx_buf[rx_head];
		rx_head = (rx_head + 1) % RX_BACKLOG;
		rx_len--;
		avr_raise_irq(uart_input, byte);
	}
}

static void queue_input(const uint8_t *data, size_t n)
{
	for (size_t i = 0; i < n && rx_len < RX_BACKLOG; i++, rx_len++)
		rx_buf[(rx_head + rx_len) % RX_BACKLOG] = data[i];
}

/* Like a USB-serial bridge with nobody listening: output is dropped while
 * the port is closed or the host does not read. */
static void flush_output(void)
{
	if (tx_len && host_opens > 0) {
		ssize_t n = write(master_fd, tx_buf, tx_len);
		(void)n;
	}
	tx_len = 0;
}

static struct timespec now_mono(void)
{
	struct timespec t;
	clock_gettime(CLOCK_MONOTONIC, &t);
	return t;
}

static double seconds_between(struct timespec a, struct timespec b)
{
	return (double)(b.tv_sec - a.tv_sec) + (double)(b.tv_nsec - a.tv_nsec) * 1e-9;
}

static void start_boot(void)
{
	uint64_t before = sim_cycles();
	avr_reset(avr);
	/* A reset makes every pin an input: the lamp's relay drops.  simavr
	 * raises no pin change for it, so say it here. */
	if (lamp == 1)
		set_lamp(0);
	stop_extint_polling();
	cycle_offset = before - avr->cycle;
	rx_len = 0;
	tx_len = 0;
	uart_xoff = 0;
	booting = 1;
	boot_deadline = now_mono();
	boot_deadline.tv_nsec += boot_ms * 1000000L;
	boot_deadline.tv_sec += boot_deadline.tv_nsec / 1000000000L;
	boot_deadline.tv_nsec %= 1000000000L;
	printf("RESET sim_us=%llu\n", (unsigned long long)cycles_to_us(sim_cycles()));
}

/* Packet mode: every read starts with a control byte; 0 means data follows. */
static void read_master(void)
{
	uint8_t buf[1025];
	ssize_t n = read(master_fd, buf, sizeof buf);
	if (n <= 0)
		return;
	if (buf[0] == TIOCPKT_DATA) {
		if (!booting)   /* the bootloader would eat bytes sent during reset */
			queue_input(buf + 1, (size_t)n - 1);
	} else if ((buf[0] & TIOCPKT_FLUSHREAD) && booting) {
		booting = 0;   /* the host has flushed its input: safe to print the banner */
	}
}

/* Open and close events of the slave device, in order. */
static void read_open_events(void)
{
	char buf[4096] __attribute__((aligned(__alignof__(struct inotify_event))));
	ssize_t n;
	while ((n = read(inotify_fd, buf, sizeof buf)) > 0) {
		for (char *p = buf; p < buf + n; p += sizeof(struct inotify_event) + ((struct inotify_event *)p)->len) {
			const struct inotify_event *ev = (const struct inotify_event *)p;
			if (ev->wd != watch_id)
				continue;
			if (ev->mask & IN_OPEN) {
				if (host_opens++ == 0 && dtr_reset)
					start_boot();
			} else if (ev->mask & (IN_CLOSE_WRITE | IN_CLOSE_NOWRITE)) {
				if (host_opens > 0)
					host_opens--;
			}
		}
	}
}

static void service_pty(void)
{
	read_open_events();
	struct pollfd p = { .fd = master_fd, .events = POLLIN };
	if (host_opens > 0 && poll(&p, 1, 0) > 0 && (p.revents & POLLIN))
		read_master();
	if (booting && seconds_between(boot_deadline, now_mono()) >= 0)
		booting = 0;
}

static void publish_link(void)
{
	if (!link_path)
		return;
	char tmp[512];
	snprintf(tmp, sizeof tmp, "%s.%d.tmp", link_path, (int)getpid());
	unlink(tmp);
	if (symlink(slave_path, tmp) != 0 || rename(tmp, link_path) != 0) {
		fprintf(stderr, "simavr_pty: cannot create link %s -> %s: %s\n",
		        link_path, slave_path, strerror(errno));
		exit(1);
	}
}

static void open_pty(void)
{
	int master, slave_fd;
	if (openpty(&master, &slave_fd, slave_path, NULL, NULL) != 0) {
		perror("simavr_pty: openpty");
		exit(1);
	}
	struct termios t;
	tcgetattr(slave_fd, &t);
	cfmakeraw(&t);
	cfsetspeed(&t, B115200);
	tcsetattr(slave_fd, TCSANOW, &t);
	close(slave_fd);   /* from now on every open and close is the host's */
	int on = 1;
	ioctl(master, TIOCPKT, &on);
	fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
	master_fd = master;
	host_opens = 0;
	if (watch_id >= 0)
		inotify_rm_watch(inotify_fd, watch_id);
	watch_id = inotify_add_watch(inotify_fd, slave_path, IN_OPEN | IN_CLOSE_WRITE | IN_CLOSE_NOWRITE);
	if (watch_id < 0) {
		fprintf(stderr, "simavr_pty: cannot watch %s: %s\n", slave_path, strerror(errno));
		exit(1);
	}
	publish_link();
}

/* ---- signals and main loop --------------------------------------------- */

static volatile sig_atomic_t stop_requested, replug_requested;

static void on_stop_signal(int sig) { (void)sig; stop_requested = 1; }
static void on_replug_signal(int sig) { (void)sig; replug_requested = 1; }

static void replug(void)
{
	replug_requested = 0;
	int old = master_fd;
	open_pty();
	close(old);
	printf("REPLUG %s\n", slave_path);
}

/* simavr logs to stdout; keep stdout for our events and drop its chatter. */
static void log_to_stderr(avr_t *unused, const int level, const char *format, va_list ap)
{
	(void)unused;
	if (level <= LOG_WARNING)
		vfprintf(stderr, format, ap);
}

/* simavr's default sleep callback usleep()s through every AVR sleep to keep
 * wall time; throttle() does that here, in larger and fewer waits. */
static void skip_sleep(avr_t *unused, avr_cycle_count_t how_long)
{
	(void)unused; (void)how_long;
}

static void load_firmware(const char *elf_path)
{
	elf_firmware_t fw;
	memset(&fw, 0, sizeof fw);
	if (elf_read_firmware(elf_path, &fw) != 0) {
		fprintf(stderr, "simavr_pty: cannot read firmware %s\n", elf_path);
		exit(1);
	}
	/* An Arduino ELF carries no .mmcu section: name the Uno's chip and clock. */
	strcpy(fw.mmcu, MCU);
	fw.frequency = F_CPU_HZ;
	avr = avr_make_mcu_by_name(fw.mmcu);
	if (!avr || avr_init(avr) != 0) {
		fprintf(stderr, "simavr_pty: simavr does not know %s\n", MCU);
		exit(1);
	}
	avr_load_firmware(avr, &fw);
	avr->frequency = F_CPU_HZ;
	avr->sleep = skip_sleep;
}

static void attach_uart(void)
{
	uint32_t flags = 0;   /* no stdio echo, no usleep on UDR polling */
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	uart_input = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
	                        on_uart_output, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
	                        on_uart_xon, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
	                        on_uart_xoff, NULL);
}

static void attach_drivers(void)
{
	watch_pin('D', 2, on_step, &axes[0]);
	watch_pin('D', 3, on_step, &axes[1]);
	watch_pin('D', 5, on_dir, &axes[0]);
	watch_pin('D', 6, on_dir, &axes[1]);
	watch_pin('B', 0, on_enable, NULL);
	watch_pin('C', 3, on_lamp, NULL);
	stop_extint_polling();
}

/* Wait up to `seconds`, waking early for the host: input on the pty (polled
 * only while the host holds it open, else POLLHUP would return at once) or
 * an open/close of the port. */
static void wait_for_host(double seconds)
{
	struct pollfd fds[2] = { { .fd = inotify_fd, .events = POLLIN },
	                         { .fd = master_fd, .events = POLLIN } };
	poll(fds, host_opens > 0 ? 2 : 1, (int)(seconds * 1000));
}

/* Keep simulated time from running ahead of speed x wall time; a simulation
 * that falls far behind (busy machine) is not allowed to sprint later. */
static void throttle(double speed, struct timespec *wall_ref, uint64_t *cycle_ref)
{
	if (speed <= 0)
		return;
	double sim_s = (double)(sim_cycles() - *cycle_ref) / F_CPU_HZ;
	double wall_s = seconds_between(*wall_ref, now_mono());
	double ahead = sim_s / speed - wall_s;
	if (ahead > 0.005) {
		wait_for_host(ahead);
	} else if (ahead < -0.1) {
		*wall_ref = now_mono();
		*cycle_ref = sim_cycles();
	}
}

static int run_chunk(void)
{
	uint64_t end = avr->cycle + CHUNK_CYCLES;
	while (avr->cycle < end) {
		int state = avr_run(avr);
		if (state == cpu_Done || state == cpu_Crashed) {
			fprintf(stderr, "simavr_pty: firmware stopped (state %d) at %llu us\n", state,
			        (unsigned long long)cycles_to_us(sim_cycles()));
			return -1;
		}
	}
	return 0;
}

static void usage(void)
{
	fprintf(stderr, "usage: simavr_pty [--link PATH] [--speed X] [--boot-ms N] [--no-dtr] firmware.elf\n"
	                "  --link PATH  also make PATH a symlink to the pty (default: none)\n"
	                "  --speed X    simulated seconds per wall second, 0 = unthrottled (default 1)\n"
	                "  --boot-ms N  longest hold in reset after the port opens (default 250)\n"
	                "  --no-dtr     do not reset when the port opens (auto-reset disabled)\n");
	exit(2);
}

int main(int argc, char **argv)
{
	double speed = 1.0;
	const char *elf = NULL;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--link") && i + 1 < argc)
			link_path = argv[++i];
		else if (!strcmp(argv[i], "--speed") && i + 1 < argc)
			speed = atof(argv[++i]);
		else if (!strcmp(argv[i], "--boot-ms") && i + 1 < argc)
			boot_ms = atol(argv[++i]);
		else if (!strcmp(argv[i], "--no-dtr"))
			dtr_reset = 0;
		else if (argv[i][0] != '-' && !elf)
			elf = argv[i];
		else
			usage();
	}
	if (!elf)
		usage();
	setvbuf(stdout, NULL, _IOLBF, 0);
	prctl(PR_SET_PDEATHSIG, SIGTERM);   /* never outlive the test or shell that started us */
	signal(SIGTERM, on_stop_signal);
	signal(SIGINT, on_stop_signal);
	signal(SIGUSR1, on_replug_signal);

	avr_global_logger_set(log_to_stderr);
	load_firmware(elf);
	attach_uart();
	attach_drivers();
	inotify_fd = inotify_init1(IN_NONBLOCK | IN_CLOEXEC);
	if (inotify_fd < 0) {
		perror("simavr_pty: inotify_init1");
		return 1;
	}
	open_pty();
	printf("PTY %s\n", slave_path);

	struct timespec wall_ref = now_mono();
	uint64_t cycle_ref = sim_cycles();
	int rc = 0;
	while (!stop_requested) {
		if (replug_requested)
			replug();
		service_pty();
		if (booting) {
			wait_for_host(0.001);
			wall_ref = now_mono();
			cycle_ref = sim_cycles();
			continue;
		}
		feed_uart();
		if (run_chunk() != 0) {
			rc = 1;
			break;
		}
		flush_output();
		if (motion_active && sim_cycles() - last_step_at > MOTION_QUIET_CYCLES)
			print_motion();
		throttle(speed, &wall_ref, &cycle_ref);
	}
	if (link_path)
		unlink(link_path);
	return rc;
}
