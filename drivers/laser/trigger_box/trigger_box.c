/*
 * hil trigger box: counts the laser's Q-switch sync pulses and stamps each on its own clock.
 *
 * Board: an ATmega328P at 16 MHz (Arduino Uno or Nano class). The sync TTL goes to ICP1
 * (PB0, Arduino pin D8); Timer1's input capture latches the timer in hardware on the edge, so
 * a pulse's time does not depend on interrupt latency or on what the main loop is doing.
 *
 * The serial line (115200 8N1) carries, as drivers/laser/trigger.py reads it:
 *   box -> host   "P <pulse_id> <t_us>\r\n"  for every counted edge, ids from 1 since reset
 *   host -> box   "SYNC?\r\n"                 (either line ending ends a line)
 *   box -> host   "T <t_us>\r\n"               the box clock when the request's line ended
 * Times are microseconds since reset, decimal, no leading zeros. Nothing else is ever sent, and
 * lines the box does not know are ignored, so the host parser has nothing to skip.
 *
 * Clock: Timer1 free-runs at F_CPU / 8 (0.5 us a tick at 16 MHz); a 32-bit overflow count
 * extends it to 48 bits (about 4.4 years). The printed microseconds are ticks / 2.
 *
 * An edge within HOLDOFF_US of the last counted one is ringing on the cable, not a pulse: it is
 * not counted. A pulse the serial line could not carry (the queue full) still takes its id, so
 * the host sees a gap in the ids rather than a wrong pairing.
 */

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>

#ifndef F_CPU
#error "F_CPU must be defined (the Makefile sets it)"
#endif
#ifndef BAUD
#define BAUD 115200
#endif
/* 115200 baud from 16 MHz is 2.1 % fast with U2X, as on every Arduino; the board's USB bridge
 * (the Uno's ATmega16U2) runs from the same 16 MHz and makes the same error, so they agree. */
#define BAUD_TOL 3
#include <util/setbaud.h>

#ifndef SYNC_FALLING_EDGE
#define SYNC_FALLING_EDGE 0 /* 1 behind an inverting stage such as a 6N137 optocoupler */
#endif
#ifndef HOLDOFF_US
#define HOLDOFF_US 1000UL
#endif

#define TICKS_PER_US (F_CPU / 8UL / 1000000UL)
#if TICKS_PER_US < 1
#error "F_CPU / 8 must be at least 1 MHz"
#endif
#define HOLDOFF_TICKS ((uint64_t)HOLDOFF_US * TICKS_PER_US)

#define QUEUE_LEN 16 /* a power of two; 1.6 s of pulses at 10 Hz */
#define LINE_MAX 8   /* "SYNC?" and a little room */

struct captured {
    uint32_t id;
    uint64_t ticks;
};

static volatile uint32_t overflows;         /* Timer1 overflows since reset: the upper 32 bits */
static volatile uint32_t pulse_id;          /* edges counted since reset */
static volatile uint64_t last_edge_ticks;
static volatile uint8_t have_edge;
static struct captured queue[QUEUE_LEN];
static volatile uint8_t queue_head, queue_tail; /* head: next to write (ISR), tail: next to send */

static volatile uint8_t sync_pending;
static volatile uint64_t sync_ticks;
static char line[LINE_MAX];
static uint8_t line_len;                    /* LINE_MAX + 1: an overlong line, ignored to its end */

/* The 48-bit tick count of a 16-bit reading `low` taken now, interrupts off. If an overflow is
 * pending and the reading is from the timer's lower half, the timer wrapped before the reading
 * but the overflow interrupt has not run yet. */
static uint64_t extend(uint16_t low)
{
    uint32_t high = overflows;
    if ((TIFR1 & _BV(TOV1)) && low < 0x8000u) {
        high++;
    }
    return ((uint64_t)high << 16) | low;
}

static uint64_t now_ticks_isr(void)
{
    return extend(TCNT1);
}

ISR(TIMER1_OVF_vect)
{
    overflows++;
}

ISR(TIMER1_CAPT_vect)
{
    uint64_t ticks = extend(ICR1);
#if HOLDOFF_US > 0
    if (have_edge && ticks - last_edge_ticks < HOLDOFF_TICKS) {
        return;
    }
#endif
    have_edge = 1;
    last_edge_ticks = ticks;
    uint32_t id = ++pulse_id;
    uint8_t next = (uint8_t)((queue_head + 1u) & (QUEUE_LEN - 1u));
    if (next == queue_tail) {
        return; /* the id is spent: the host sees the gap */
    }
    queue[queue_head].id = id;
    queue[queue_head].ticks = ticks;
    queue_head = next;
}

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A;
    char c = (char)UDR0;
    if (status & (_BV(FE0) | _BV(DOR0))) {
        line_len = LINE_MAX + 1; /* a damaged line is no request */
        return;
    }
    if (c == '\r' || c == '\n') {
        if (line_len == 5 && line[0] == 'S' && line[1] == 'Y' && line[2] == 'N' && line[3] == 'C' &&
            line[4] == '?' && !sync_pending) {
            sync_ticks = now_ticks_isr();
            sync_pending = 1;
        }
        line_len = 0;
    } else if (line_len < LINE_MAX) {
        line[line_len++] = c;
    } else {
        line_len = LINE_MAX + 1;
    }
}

static void put_byte(uint8_t byte)
{
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = byte;
}

static void put_text(const char *text)
{
    while (*text) {
        put_byte((uint8_t)*text++);
    }
}

/* Decimal digits of `value`, written backwards ending at `end`, at least `min_width` of them;
 * returns where they start. avr-libc's printf has no 64-bit conversions. */
static char *digits_before(char *end, uint32_t value, uint8_t min_width)
{
    uint8_t written = 0;
    do {
        *--end = (char)('0' + value % 10u);
        value /= 10u;
        written++;
    } while (value != 0u || written < min_width);
    return end;
}

static void put_u32(uint32_t value)
{
    char text[11];
    text[10] = '\0';
    put_text(digits_before(text + 10, value, 1));
}

/* One 64-bit division splits the value into 32-bit parts, which are cheap to print. */
static void put_u64(uint64_t value)
{
    char text[21];
    char *start = text + 20;
    *start = '\0';
    uint32_t high = (uint32_t)(value / 1000000000ULL);
    uint32_t low = (uint32_t)(value % 1000000000ULL);
    if (high != 0u) {
        start = digits_before(start, low, 9);
        start = digits_before(start, high, 1);
    } else {
        start = digits_before(start, low, 1);
    }
    put_text(start);
}

static void put_us(uint64_t ticks)
{
    put_u64(ticks / TICKS_PER_US);
}

static void setup(void)
{
    /* Serial */
    UBRR0H = UBRRH_VALUE;
    UBRR0L = UBRRL_VALUE;
#if USE_2X
    UCSR0A = _BV(U2X0);
#else
    UCSR0A = 0;
#endif
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    /* ICP1 = PB0 as an input without pull-up: the front end drives it (see README.md) */
    DDRB &= (uint8_t)~_BV(DDB0);
    PORTB &= (uint8_t)~_BV(PORTB0);

    /* Timer1: normal mode, clk/8, noise canceller on, capture on the chosen edge */
    TCCR1A = 0;
    TCNT1 = 0;
    TIFR1 = _BV(ICF1) | _BV(TOV1);
    TIMSK1 = _BV(ICIE1) | _BV(TOIE1);
#if SYNC_FALLING_EDGE
    TCCR1B = _BV(ICNC1) | _BV(CS11);
#else
    TCCR1B = _BV(ICNC1) | _BV(ICES1) | _BV(CS11);
#endif
    set_sleep_mode(SLEEP_MODE_IDLE); /* the timer and the UART keep running */
}

int main(void)
{
    setup();
    sei();
    for (;;) {
        cli();
        if (sync_pending) {
            uint64_t ticks = sync_ticks;
            sync_pending = 0;
            sei();
            put_text("T ");
            put_us(ticks);
            put_text("\r\n");
            continue;
        }
        if (queue_tail != queue_head) {
            struct captured pulse = queue[queue_tail];
            queue_tail = (uint8_t)((queue_tail + 1u) & (QUEUE_LEN - 1u));
            sei();
            put_text("P ");
            put_u32(pulse.id);
            put_byte(' ');
            put_us(pulse.ticks);
            put_text("\r\n");
            continue;
        }
        /* Nothing to send: sleep until an interrupt. sei takes effect after the next
         * instruction, so an interrupt between the checks and sleep still wakes it. */
        sleep_enable();
        sei();
        sleep_cpu();
        sleep_disable();
    }
}
