function hilSendFrame(RData)
%HILSENDFRAME  Send one Vantage acquisition to hil as one frame message over TCP.
%
%   hilSendFrame(RData)      called by the Vantage sequence (Process classname 'External') with
%                            the receive buffer frame just transferred to the host.
%   hilSendFrame('close')    release the TCP port and forget the configuration (use before
%                            changing hilCfg, or when the experiment ends).
%   hilSendFrame('selftest') check the byte layout and the CRC32 against known values.
%
%   The bytes are defined in ../WIRE.md and in drivers/scanner/wire.py; this file must stay
%   consistent with both. In short: a 76-byte little-endian header (magic 'HILV', version 1,
%   header length, frame counter, pulse id, trigger time in ns, n_samples, n_channels, fs,
%   sound speed, element pitch, t0, payload length), the int16 payload in MATLAB's own
%   column-major order (all samples of element 1, then element 2, ...), then the CRC32 (zlib's)
%   of header + payload as a little-endian uint32.
%
%   This host is the TCP server (tcpserver, MATLAB R2021a or later); hil connects as the
%   client, and may disconnect and reconnect at any time. The frame counter advances on every
%   call, whether or not a client is connected, so hil sees what it missed as a counter gap.
%
% Configuration: an optional struct `hilCfg` in the base workspace, read on the first call.
% Every field has a default; the acquisition fields default to values derived from the SetUp
% script's own Trans, Receive and Resource structures (also read from the base workspace).
%   hilCfg.port             TCP port to listen on                         (default 30100)
%   hilCfg.address          address to listen on                          (default '0.0.0.0')
%   hilCfg.writeTimeout_s   a client that stops reading longer than this is dropped (default 2)
%   hilCfg.receiveIndex     which Receive() entry's rows make up the frame (default 1)
%   hilCfg.rows             sample rows of RData to send       (Receive(k).startSample:endSample)
%   hilCfg.columns          RData column of each element, in element order (Trans.Connector)
%   hilCfg.fs_hz            sampling rate of RData                         (from Receive/Trans)
%   hilCfg.sound_speed_m_s  the speed of sound the sequence assumes (Resource.Parameters)
%   hilCfg.element_pitch_m  element pitch                                  (from Trans)
%   hilCfg.t0_s             time of the first sent sample after the laser trigger
%                           (default 2*startDepth/frequency + triggerDelay_s)
%   hilCfg.triggerDelay_s   delay from the laser's sync output to the acquisition start (0)
%   hilCfg.callLatency_s    typical delay from the trigger to this call; subtracted from the
%                           host time to estimate the trigger time (default 0; hil's temporal
%                           calibration measures what remains)
%   hilCfg.pulseIdOffset    added to the acquisition count to form pulse_id (default 0)
%
% Hooking it into a SetUp script (illustrative; compare with your release's examples that use
% an 'External' Process, in particular for the trigger-in condition names):
%
%   clear hilSendFrame                     % drop a previous run's server and configuration
%   hilCfg.port = 30100;                   % SetUp scripts run in the base workspace
%
%   Process(1).classname = 'External';
%   Process(1).method = 'hilSendFrame';
%   Process(1).Parameters = {'srcbuffer', 'receive', ... % hand over the RcvData buffer
%                            'srcbufnum', 1, ...
%                            'srcframenum', -1, ...      % the frame just transferred
%                            'dstbuffer', 'none'};
%   % (Vantage 4.x may also require the function to be listed in the EF / external function
%   %  definitions of the script; check your release.)
%
%   SeqControl(1).command = 'triggerIn';   % wait for the laser's Q-switch sync
%   SeqControl(1).condition = 'Trigger_1_Rising';
%   SeqControl(1).argument = 0;            % see your release: 0 waits without a timeout
%   SeqControl(2).command = 'jump';
%   SeqControl(2).argument = 1;
%   nsc = 3;
%   n = 1;
%   for i = 1:Resource.RcvBuffer(1).numFrames
%       Event(n).info = 'laser trigger, receive only';
%       Event(n).tx = 1;                   % a TX entry with zero apodisation: no transmit
%       Event(n).rcv = i;                  % Receive(i).framenum = i, acqNum = 1
%       Event(n).recon = 0;
%       Event(n).process = 0;
%       Event(n).seqControl = [1, nsc];
%       SeqControl(nsc).command = 'transferToHost';
%       nsc = nsc + 1;
%       n = n + 1;
%       Event(n).info = 'send the frame to hil';
%       Event(n).tx = 0;
%       Event(n).rcv = 0;
%       Event(n).recon = 0;
%       Event(n).process = 1;              % Process(1): this function
%       Event(n).seqControl = 0;
%       n = n + 1;
%   end
%   Event(n - 1).seqControl = 2;           % loop back to the first event
%
% Timing: one acquisition per laser trigger, so the acquisition count is the trigger count
% (pulse_id) and this function must return well within the 100 ms between pulses at 10 Hz.
% write() blocks while hil's receive window is full; hil reads continuously into a queue, so
% that only happens when hil has stalled, and writeTimeout_s bounds it.

persistent server cfg frameCounter wasConnected

if ischar(RData) || isstring(RData)
    switch char(RData)
        case 'close'
            server = [];          % deleting the tcpserver object releases the port
            cfg = [];
            frameCounter = [];
            wasConnected = [];
        case 'selftest'
            localSelfTest();
        otherwise
            error('hilSendFrame:command', 'unknown command "%s"', char(RData));
    end
    return
end

% The host clock is read first, as close to the trigger as this function gets.
tNs = localNowNs();

if isempty(cfg)
    localCheckEndian();
    cfg = localConfig();
    server = tcpserver(cfg.address, cfg.port, 'Timeout', cfg.writeTimeout_s);
    frameCounter = uint64(0);
    wasConnected = false;
    fprintf('hilSendFrame: listening on %s:%d\n', cfg.address, cfg.port);
end

counter = frameCounter;
frameCounter = frameCounter + 1;   % every acquisition, sent or not

if ~server.Connected
    if wasConnected
        fprintf('hilSendFrame: hil disconnected at frame %d\n', counter);
        wasConnected = false;
    end
    return
end
wasConnected = true;

pulseId = counter + uint64(cfg.pulseIdOffset);
tNs = tNs - int64(round(cfg.callLatency_s * 1e9));
msg = localEncode(RData(cfg.rows, cfg.columns), counter, pulseId, tNs, cfg);
try
    write(server, msg, 'uint8');
catch err
    % The client went away or stopped reading: drop this frame; the counter gap tells hil.
    fprintf('hilSendFrame: write of frame %d failed: %s\n', counter, err.message);
    wasConnected = false;
end
end


function msg = localEncode(block, counter, pulseId, tNs, cfg)
% One wire message; also used by the self test.
if ~isa(block, 'int16')
    block = int16(block);
end
[nSamples, nChannels] = size(block);
payload = typecast(reshape(block, 1, []), 'uint8');  % column-major, little-endian (x86)
header = [uint8('HILV'), ...
    typecast(uint16(1), 'uint8'), ...                        % version
    typecast(uint16(76), 'uint8'), ...                       % header length
    typecast(uint64(counter), 'uint8'), ...
    typecast(uint64(pulseId), 'uint8'), ...
    typecast(int64(tNs), 'uint8'), ...
    typecast(uint32(nSamples), 'uint8'), ...
    typecast(uint32(nChannels), 'uint8'), ...
    typecast(double(cfg.fs_hz), 'uint8'), ...
    typecast(double(cfg.sound_speed_m_s), 'uint8'), ...
    typecast(double(cfg.element_pitch_m), 'uint8'), ...
    typecast(double(cfg.t0_s), 'uint8'), ...
    typecast(uint32(numel(payload)), 'uint8')];
if numel(header) ~= 76
    error('hilSendFrame:header', 'header is %d bytes, expected 76', numel(header));
end
body = [header, payload];
msg = [body, typecast(localCrc32(body), 'uint8')];
end


function crc = localCrc32(bytes)
% CRC-32 as zlib computes it (reflected polynomial 0xEDB88320, init and final xor 0xFFFFFFFF).
% Java's implementation is fast; the table loop is a fallback for a MATLAB without a JVM and
% is too slow for large frames at 10 Hz.
persistent table
if usejava('jvm')
    engine = java.util.zip.CRC32();
    engine.update(typecast(bytes, 'int8'));
    crc = uint32(engine.getValue());
    return
end
if isempty(table)
    table = zeros(1, 256, 'uint32');
    for n = 0:255
        c = uint32(n);
        for k = 1:8
            if bitand(c, uint32(1))
                c = bitxor(uint32(3988292384), bitshift(c, -1));  % 0xEDB88320
            else
                c = bitshift(c, -1);
            end
        end
        table(n + 1) = c;
    end
end
crc = uint32(4294967295);
for b = bytes
    index = bitand(bitxor(crc, uint32(b)), uint32(255));
    crc = bitxor(table(index + 1), bitshift(crc, -8));
end
crc = bitxor(crc, uint32(4294967295));
end


function tNs = localNowNs()
% UNIX time in ns on this host; resolution about a microsecond.
s = posixtime(datetime('now', 'TimeZone', 'UTC'));
whole = floor(s);
tNs = int64(whole) * int64(1000000000) + int64(round((s - whole) * 1e6)) * int64(1000);
end


function localCheckEndian()
[~, ~, endian] = computer();
if endian ~= 'L'
    error('hilSendFrame:endian', 'the wire format is little-endian; this host is not');
end
end


function cfg = localConfig()
cfg = struct();
if evalin('base', 'exist(''hilCfg'', ''var'')')
    cfg = evalin('base', 'hilCfg');
end
cfg = localDefault(cfg, 'port', 30100);
cfg = localDefault(cfg, 'address', '0.0.0.0');
cfg = localDefault(cfg, 'writeTimeout_s', 2);
cfg = localDefault(cfg, 'receiveIndex', 1);
cfg = localDefault(cfg, 'triggerDelay_s', 0);
cfg = localDefault(cfg, 'callLatency_s', 0);
cfg = localDefault(cfg, 'pulseIdOffset', 0);

needed = {'rows', 'columns', 'fs_hz', 'sound_speed_m_s', 'element_pitch_m', 't0_s'};
if all(isfield(cfg, needed))
    return
end
Trans = evalin('base', 'Trans');
Receive = evalin('base', 'Receive');
Resource = evalin('base', 'Resource');
r = Receive(cfg.receiveIndex);
f_hz = Trans.frequency * 1e6;                      % Trans.frequency is in MHz
c_m_s = Resource.Parameters.speedOfSound;
if ~isfield(cfg, 'rows')
    cfg.rows = r.startSample:r.endSample;
end
if ~isfield(cfg, 'columns')
    cfg.columns = reshape(Trans.Connector, 1, []);
end
if ~isfield(cfg, 'fs_hz')
    if isfield(r, 'decimSampleRate') && ~isempty(r.decimSampleRate)
        cfg.fs_hz = r.decimSampleRate * 1e6;        % MHz
    else
        cfg.fs_hz = r.samplesPerWave * f_hz;
    end
end
if ~isfield(cfg, 'sound_speed_m_s')
    cfg.sound_speed_m_s = c_m_s;
end
if ~isfield(cfg, 'element_pitch_m')
    if isfield(Trans, 'spacingMm') && ~isempty(Trans.spacingMm)
        cfg.element_pitch_m = Trans.spacingMm * 1e-3;
    else
        cfg.element_pitch_m = Trans.spacing * c_m_s / f_hz;   % spacing in wavelengths
    end
end
if ~isfield(cfg, 't0_s')
    % startDepth is in wavelengths of a round trip; a receive-only photoacoustic acquisition
    % starts at the trigger, so the first sample lies 2*startDepth/f after it.
    cfg.t0_s = 2 * r.startDepth / f_hz + cfg.triggerDelay_s;
end
end


function s = localDefault(s, name, value)
if ~isfield(s, name) || isempty(s.(name))
    s.(name) = value;
end
end


function localSelfTest()
% Known answers shared with the Python side: zlib.crc32(b'123456789') == 0xCBF43926, and the
% payload of samples(i, j) = i*1000 + j (0-based) starts with element 0's samples.
check = localCrc32(uint8('123456789'));
assert(check == uint32(3421780262), 'CRC32 check value wrong: %u', check);
[i, j] = ndgrid(0:2, 0:1);
block = int16(i * 1000 + j);
cfg = struct('fs_hz', 20.8e6, 'sound_speed_m_s', 1540, 'element_pitch_m', 0.3e-3, 't0_s', 1.5e-6);
msg = localEncode(block, uint64(7), uint64(9), int64(-5), cfg);
assert(numel(msg) == 76 + 3 * 2 * 2 + 4, 'message length wrong');
assert(isequal(msg(1:4), uint8('HILV')), 'magic wrong');
assert(isequal(typecast(msg(77:82), 'int16'), int16([0 1000 2000])), 'payload is not column-major');
assert(typecast(msg(9:16), 'uint64') == 7 && typecast(msg(25:32), 'int64') == -5, 'counters wrong');
% The same frame encoded by drivers/scanner/wire.py ends in this CRC (tests/test_scanner.py
% checks the Python side of this known answer).
assert(typecast(msg(end-3:end), 'uint32') == uint32(2244104235), 'message differs from wire.py');
fprintf('hilSendFrame: self test passed\n');
end
